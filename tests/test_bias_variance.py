"""bias_variance.py: a tiny run writes the CSV and the PNG, with sane rows, reproducibly."""

import contextlib
import csv
import io

import pytest

import bias_variance


def run_tiny(out):
    return bias_variance.main(["--seeds", "2", "--episodes", "300", "--out", str(out)])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One tiny run for the tests that read it: its folder, its rows and the table it printed."""
    out, table = tmp_path_factory.mktemp("bias_variance") / "a", io.StringIO()
    with contextlib.redirect_stdout(table):
        rows = run_tiny(out)
    return out, rows, table.getvalue()


def test_tiny_run(tiny):
    out, rows, table = tiny
    for name in bias_variance.LEARNERS:
        assert name in table
    with open(out / "curves.csv", newline="") as f:
        curves = list(csv.DictReader(f))
    assert {r["learner"] for r in curves} == set(bias_variance.LEARNERS)
    assert {r["seed"] for r in curves} == {"0", "1"}
    assert len(curves) == len(bias_variance.LEARNERS) * 2 * (300 // 50)
    assert all(0.0 <= float(r["greedy_success"]) <= 0.7442 for r in curves)
    assert sorted({int(r["episode"]) for r in curves}) == list(range(50, 301, 50))
    assert (out / "bias_variance.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    by_name = {r["learner"]: r for r in rows}
    assert by_name["Q-network, 64 hidden"]["parameters"] == 16 * 64 + 64 + 64 * 4 + 4
    for r in rows:
        assert 0.0 <= r["reached"] <= 1.0 and 0.0 <= r["final_mean"] <= 0.7442


def test_same_seeds_same_csv_other_seeds_other_curves(tiny, tmp_path):
    run_tiny(tmp_path / "b")
    assert (tiny[0] / "curves.csv").read_text() == (tmp_path / "b" / "curves.csv").read_text()
    with open(tiny[0] / "curves.csv", newline="") as f:
        curves = list(csv.DictReader(f))
    of_seed = lambda seed: [(r["learner"], r["episode"], r["greedy_success"]) for r in curves if r["seed"] == seed]
    assert of_seed("0") != of_seed("1")  # a seed ignored would give each seed the same curves


def test_parameter_counts_match_the_networks():
    import bot_4_q_network
    from atari_model import parameter_count

    for name, (module, extra, _, count) in bias_variance.LEARNERS.items():
        if module is bot_4_q_network:
            assert parameter_count(bot_4_q_network.QNetwork(16, 4, extra["hidden"])) == count


def test_sample_complexity_summary():
    curves = [[(50, 0.2), (100, 0.71), (150, 0.5)], [(50, 0.1), (100, 0.2), (150, 0.3)],
              [(50, 0.72), (100, 0.72), (150, 0.72)]]
    row = bias_variance.summarize("Q-table (bot_3)", curves, 0.70, 150)
    assert row["reached"] == 2 / 3 and row["median"] == 100 and row["min"] == 50
    assert row["max"] == float("inf")
    assert abs(row["final_mean"] - (0.5 + 0.3 + 0.72) / 3) < 1e-12
