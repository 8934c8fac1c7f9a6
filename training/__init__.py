"""What surrounds bot_6_train.py's deep Q-learning: its variants, and the machinery of a run.

The variants, each a subclass or a wrapper of the trainer's learner or replay buffer:

* `prioritized_replay`: drawing replayed transitions in proportion to their last loss (a sum tree);
* `munchausen`: Munchausen's target, the scaled log-policy added to the reward;
* `distill`: learning a teacher network's quantiles and choices instead of the rewards'.

The machinery, none of it needed to follow the algorithm:

* `options`: each option declared once, the command line and recipes made from the declarations,
  and the schedules of the options that change during a run;
* `checkpoint`: saving a run and resuming it (safetensors, small enough to commit);
* `replay_file`: the replay buffer kept on the disk across stops (--keep-replay on);
* `supervisor`: what watches over the loop: log rows, evaluations, checkpoints, the progress bar, Ctrl-C;
* `logs`: the CSV logs, the training clock and the learning curve;
* `model_files`: the networks a run writes (the best one, --export, --average) and their cards;
* `run_scores`: runs' training-game scores side by side, at equal frames and hours;
* `dopamine`: a run's scores beside Dopamine's published curves;
"""
