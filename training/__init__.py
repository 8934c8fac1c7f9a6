"""The machinery around bot_6_train.py's deep Q-learning, none of it needed to follow the algorithm.

* `options`: the command line, recipes (a whole run's options and schedules in one JSON file),
  and the schedules of the options that may change during a run;
* `prioritized_replay`: drawing replayed transitions in proportion to their last loss (a sum tree);
* `checkpoint`: saving a run and resuming it (safetensors, small enough to commit);
* `records`: what the loop writes as it goes: log rows, evaluations, checkpoints, a progress bar;
* `logs`: the CSV logs, the training clock and the learning curve;
* `models`: evaluating a network, its model card, and exporting or averaging networks.
"""
