"""training.run_scores: training-game scores of runs at equal frames and at equal hours."""

import csv

import pytest

from training import run_scores, dopamine, logs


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
    run_scores.main([str(tmp_path / "fast"), str(tmp_path / "slow"), "--hours-every", "0.25",
                       "--png", str(tmp_path / "runs.png")])
    out = capsys.readouterr().out
    assert "| fast | 100 |" in out  # by frames: the slower run reaches 1.5M, so one point
    assert "| slow | 50 |" in out
    # and the window that ends where the slower run ends, (0.5M, 1.5M]: (100 + 3 * 200) / 4 and (2 * 50 + 80) / 3
    assert "| 1M | 0.50M-1.50M |" in out and "| fast | 100 | 175 |" in out and "| slow | 50 | 60 |" in out
    assert "| fast | 100 | 300 |" in out and "| slow | - | 50 |" in out  # by hours: slow has no game by 0.25 h
    assert "fast: 2.00M frames in 0.50 training hours" in out
    fast = run_scores.read_run(str(tmp_path / "fast"))
    assert run_scores.window_mean(fast, 0, 2_000_000, 1_000_000) == pytest.approx(300)
    assert run_scores.window_mean(fast, 0, 3_000_000, 1_000_000) is None  # beyond the run's end
    assert (tmp_path / "runs.png").stat().st_size > 0


def test_runs_too_short_for_a_point_say_so(tmp_path, capsys):
    write_log(tmp_path / "long", [(1_000_000, 0.2, 3, 100), (2_000_000, 0.4, 6, 200)])
    write_log(tmp_path / "short", [(600_000, 0.3, 2, 50)])
    run_scores.main([str(tmp_path / "long"), str(tmp_path / "short")])
    out = capsys.readouterr().out
    assert out.count("(no point yet: the second-longest run has not reached the first)") == 2
    assert "| run |  |" not in out


def test_a_folder_without_a_log_is_a_one_line_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        run_scores.main([str(tmp_path)])
    assert exit_.value.code == 1
    assert "holds no train_log.csv" in capsys.readouterr().err
    (tmp_path / "train_log.csv").write_text("step,frames\n1,x\n")
    with pytest.raises(SystemExit):
        run_scores.main([str(tmp_path)])
    assert "is not a train_log.csv" in capsys.readouterr().err


PUBLISHED = """# a comment line, as in Dopamine's table
torso,agent,iteration,frames_m,mean,min_seed,max_seed,seeds
impala,IQN,0,1,200.0,150.0,250.0,5
impala,IQN,1,2,400.0,300.0,500.0,5
impala,IQN,2,3,800.0,600.0,900.0,5
nature,IQN,0,1,100.0,90.0,110.0,5
"""


def test_a_run_beside_dopamine_at_equal_frames(tmp_path, capsys):
    """Each iteration of Dopamine's curve (1M frames) beside the run's games that ended in the same
    1M frames; only the iterations the run has reached."""
    published = tmp_path / "dopamine.csv"
    published.write_text(PUBLISHED)
    # (0, 1M]: 2 games of 100; (1M, 2M]: 1 game of 100 and 3 of 300, mean 250; the run stops at 2.5M
    write_log(tmp_path / "run", [(1_000_000, 0.2, 2, 100), (1_500_000, 0.3, 3, 100), (2_000_000, 0.4, 6, 300),
                                 (2_500_000, 0.5, 7, 900)])
    dopamine.main([str(tmp_path / "run"), "--published", str(published), "--every", "1",
                   "--png", str(tmp_path / "beside.png")])
    out = capsys.readouterr().out
    assert "| 0M-1M | 100 | 200 | 150 to 250 | 0.50 |" in out
    assert "| 1M-2M | 250 | 400 | 300 to 500 | 0.62 |" in out
    assert "2M-3M" not in out  # the run has not reached 3M frames
    assert (tmp_path / "beside.png").stat().st_size > 0
    curve = dopamine.read_published(str(published), "IQN", "nature")
    assert curve == {1: (100.0, 90.0, 110.0)}


def test_dopamine_without_the_curve_asked_for_is_a_one_line_error(tmp_path, capsys):
    published = tmp_path / "dopamine.csv"
    published.write_text(PUBLISHED)
    write_log(tmp_path / "run", [(1_000_000, 0.2, 2, 100)])
    for args, message in ((["--agent", "C51"], "has no curve of C51 on impala: it has IQN on impala, IQN on nature"),
                          (["--published", str(tmp_path / "none.csv")], "does not exist")):
        with pytest.raises(SystemExit) as exit_:
            dopamine.main([str(tmp_path / "run"), "--published", str(published), *args])
        assert exit_.value.code == 1 and message in capsys.readouterr().err


def test_the_committed_table_holds_dopamine_s_iqn_on_impala():
    curve = dopamine.read_published(dopamine.PUBLISHED, "IQN", "impala")
    assert sorted(curve) == list(range(1, 201)) and curve[40][0] == pytest.approx(14990.8)


def test_the_run_tools_refuse_what_they_cannot_read_or_write_in_one_line(tmp_path, capsys, monkeypatch):
    import errno

    import bot_common

    published = tmp_path / "dopamine.csv"
    published.write_text(PUBLISHED)
    write_log(tmp_path / "run", [(1_000_000, 0.2, 2, 100), (2_000_000, 0.4, 6, 300)])
    run = str(tmp_path / "run")

    def refused(tool, args):
        with pytest.raises(SystemExit) as exit_:
            tool.main(args)
        out, err = capsys.readouterr()
        assert exit_.value.code == 1 and len(err.strip().splitlines()) == 1 and err.startswith("error: ")
        return out, err

    (tmp_path / "binary.csv").write_bytes(bytes(range(256)) * 4)
    _, err = refused(dopamine, [run, "--published", str(tmp_path / "binary.csv")])
    assert "is not a table of Dopamine's curves" in err
    for tool, extra in ((run_scores, []), (dopamine, ["--published", str(published)])):
        out, err = refused(tool, [run, *extra, "--png", str(tmp_path / "missing" / "x.png")])
        assert out == "" and "does not exist; create it first" in err  # before the tables

        def read_only(path, write, before_replace=None):
            raise OSError(errno.EROFS, "Read-only file system")

        with monkeypatch.context() as patch:  # root writes past permissions: a read-only disk, as its error
            patch.setattr(bot_common, "atomic_write", read_only)
            _, err = refused(tool, [run, *extra, "--png", str(tmp_path / "x.png")])
        assert err.strip() == f"error: {tmp_path / 'x.png'} could not be written (Read-only file system)"
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "train_log.csv").write_text("step,frames\n1,2\nx,3\n")
    _, err = refused(run_scores, [str(tmp_path / "foreign")])
    assert err.strip().endswith("mend or delete that line, then compare again")
