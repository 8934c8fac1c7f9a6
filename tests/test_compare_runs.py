"""training.compare_runs: training-game scores of runs at equal frames and at equal hours."""

import csv

import pytest

from training import compare_runs, logs


def write_log(folder, rows):
    """rows: (frames, hours, games so far, score_mean or "")."""
    folder.mkdir()
    with open(logs.train_log(str(folder)), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=logs.TRAIN_FIELDS, restval="")
        writer.writeheader()
        for step, (frames, hours, games, score) in enumerate(rows, 1):
            writer.writerow({"step": step * 10_000, "frames": frames, "hours": hours, "games": games,
                             "score_mean": score})


def test_scores_at_equal_frames_and_hours(tmp_path, capsys):
    # fast: 1 game in (0, 1M], 3 games scoring 200 and 1 scoring 600 in (1M, 2M]: their mean is 300
    write_log(tmp_path / "fast", [(500_000, 0.1, 0, ""), (1_000_000, 0.2, 1, 100), (1_500_000, 0.3, 4, 200),
                                  (2_000_000, 0.5, 5, 600)])
    write_log(tmp_path / "slow", [(1_000_000, 0.5, 2, 50), (1_500_000, 1.0, 3, 80)])
    compare_runs.main([str(tmp_path / "fast"), str(tmp_path / "slow"), "--hours-every", "0.25",
                       "--png", str(tmp_path / "runs.png")])
    out = capsys.readouterr().out
    assert "| fast | 100 |" in out  # by frames: the slower run reaches 1.5M, so one point
    assert "| slow | 50 |" in out
    # and the window that ends where the slower run ends, (0.5M, 1.5M]: (100 + 3 * 200) / 4 and (2 * 50 + 80) / 3
    assert "| 1M | 0.50M-1.50M |" in out and "| fast | 100 | 175 |" in out and "| slow | 50 | 60 |" in out
    assert "| fast | 100 | 300 |" in out and "| slow | - | 50 |" in out  # by hours: slow has no game by 0.25 h
    assert "fast: 2.00M frames in 0.50 training hours" in out
    fast = compare_runs.read_run(str(tmp_path / "fast"))
    assert compare_runs.window_mean(fast, 0, 2_000_000, 1_000_000) == pytest.approx(300)
    assert compare_runs.window_mean(fast, 0, 3_000_000, 1_000_000) is None  # beyond the run's end
    assert (tmp_path / "runs.png").stat().st_size > 0


def test_runs_too_short_for_a_point_say_so(tmp_path, capsys):
    write_log(tmp_path / "long", [(1_000_000, 0.2, 3, 100), (2_000_000, 0.4, 6, 200)])
    write_log(tmp_path / "short", [(600_000, 0.3, 2, 50)])
    compare_runs.main([str(tmp_path / "long"), str(tmp_path / "short")])
    out = capsys.readouterr().out
    assert out.count("(no point yet: the second-longest run has not reached the first)") == 2
    assert "| run |  |" not in out


def test_a_folder_without_a_log_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        compare_runs.main([str(tmp_path)])
    assert exit_.value.code == 1
    assert "holds no train_log.csv" in capsys.readouterr().err
    (tmp_path / "train_log.csv").write_text("step,frames\n1,x\n")
    with pytest.raises(SystemExit):
        compare_runs.main([str(tmp_path)])
    assert "is not a train_log.csv" in capsys.readouterr().err
