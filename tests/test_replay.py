"""The replay buffers rebuild exactly the stacks the network saw, and correct n-step returns;
prioritized replay draws in proportion to priority, and only what uniform replay could draw."""


import numpy as np
import pytest
import torch

import atari_model
from bot_6_train import ReplayBuffer
from training import distill
from training.prioritized_replay import PrioritizedReplay, SumTree


def make_buffer(kind, n_envs, capacity, n_step, gamma, rng):
    if kind == "prioritized":
        return PrioritizedReplay(ReplayBuffer(n_envs, capacity, n_step, gamma, rng), 0.5, 0.5)
    return ReplayBuffer(n_envs, capacity, n_step, gamma, rng)


def collect(capacity, steps, n_envs=2, n_step=3, gamma=0.9, seed=0, kind="uniform"):
    """Fill a buffer from a synthetic stream with known frames, rewards, game ends and lives.

    Frame values encode (game, time) so that any mix-up shows; games end by termination or
    (rarely) by truncation; lost lives are terminal for learning, not for the frame stack.
    """
    rng = np.random.default_rng(seed)
    replay = make_buffer(kind, n_envs, capacity * n_envs, n_step, gamma, np.random.default_rng(seed + 1))
    stack = atari_model.FrameStack(n_envs)
    history = []  # per step: (stacks, actions, rewards, terminal, boundary)
    frame = lambda: rng.integers(0, 256, size=(n_envs, 84, 84), dtype=np.uint8)
    frames = frame()
    for e in range(n_envs):
        stack.reset(e, frames[e])
    first = np.ones(n_envs, dtype=bool)
    for _ in range(steps):
        actions = rng.integers(6, size=n_envs)
        rewards = rng.choice([0.0, 1.0], size=n_envs, p=[0.7, 0.3])
        terminated = rng.random(n_envs) < 0.02
        truncated = ~terminated & (rng.random(n_envs) < 0.01)
        life_lost = rng.random(n_envs) < 0.03
        replay.add(stack.newest, first, actions, rewards, terminated | life_lost)
        history.append((stack.frames.copy(), actions, rewards, terminated | life_lost, terminated | truncated))
        frames = frame()
        ended = terminated | truncated
        stack.push(frames, ~ended)
        for e in np.flatnonzero(ended):
            stack.reset(e, frames[e])
        first = ended
    return replay, history


def expected(history, t, e, n_step, gamma):
    """n-step return, discount and next stack from the recorded stream, or None if truncated."""
    ret, discount = 0.0, gamma**n_step
    for k in range(n_step):
        _, _, rewards, terminal, boundary = history[t + k]
        ret += gamma**k * rewards[e]
        if terminal[e]:
            return ret, 0.0, None
        if boundary[e]:
            return None
    return ret, discount, history[t + n_step][0][e]


@pytest.mark.parametrize("kind", ["uniform", "prioritized"])
@pytest.mark.parametrize("capacity,steps", [(3000, 1500), (400, 1500)])
def test_stacks_and_returns_match_the_stream(capacity, steps, kind):
    n_step, gamma = 3, 0.9
    replay, history = collect(capacity, steps, n_step=n_step, gamma=gamma, kind=kind)
    oldest_step = steps - replay.size
    # frames are random, so a stack's bytes identify the (step, game) it was recorded at
    where = {history[t][0][e].tobytes(): (t, e) for t in range(oldest_step, steps) for e in range(2)}
    seen = 0
    for _ in range(20):
        states, actions, returns, discounts, next_states, weights, stored_at = replay.sample(64)
        if kind == "uniform":
            assert weights is None
        else:  # the least likely transition of the batch gets weight 1, the others less
            assert weights.max() == pytest.approx(1.0) and (weights > 0).all()
            replay.update_priorities(stored_at, np.random.default_rng(seen).random(64))  # unequal priorities
        for b in range(64):
            t, e = where[states[b].tobytes()]
            assert actions[b] == history[t][1][e]
            result = expected(history, t, e, n_step, gamma)
            assert result is not None, "a transition crossing a truncation was sampled"
            ret, discount, next_stack = result
            assert returns[b] == pytest.approx(ret)
            assert discounts[b] == pytest.approx(discount)
            if next_stack is not None:
                np.testing.assert_array_equal(next_states[b], next_stack)
            seen += 1
    assert seen == 20 * 64


@pytest.mark.parametrize("kind", ["uniform", "prioritized"])
def test_a_distillation_buffer_keeps_the_teacher_s_quantiles_of_a_state_until_its_slot_is_rewritten(kind):
    """Each replayed state gets the quantiles the teacher gives its frames now, though the buffer is
    written through several times; a state replayed again is not shown to the teacher again."""
    storage = distill.TeacherLabels(2, 2 * 40, 3, 0.9, np.random.default_rng(1))
    replay = PrioritizedReplay(storage, 0.5, 0.5) if kind == "prioritized" else storage
    quantiles = lambda states: (states.to(torch.float64).sum(dim=(2, 3))[:, None, :].expand(-1, 6, -1)
                                + torch.arange(6.0, dtype=torch.float64)[:, None])  # [B, A = 6, N' = 4], exact
    shown = []  # how many states each call showed the teacher
    teacher = lambda states: shown.append(len(states)) or quantiles(states)
    rng, replayed = np.random.default_rng(0), 0
    for step in range(300):  # the 40 slots of each game are written 7 times over
        first = (rng.random(2) < 0.05) | (step == 0)  # games begin at the first slot, as in training
        replay.add(rng.integers(0, 256, (2, 84, 84), dtype=np.uint8), first, rng.integers(6, size=2),
                   np.zeros(2, np.float32), np.zeros(2, bool))
        if step % 3 == 0 and replay.can_sample():
            batch = replay.sample(16)
            states = torch.from_numpy(batch.states)
            assert torch.equal(storage.teacher_quantiles(batch.where, states, teacher), quantiles(states)), step
            shown_before = sum(shown)
            assert torch.equal(storage.teacher_quantiles(batch.where, states, teacher), quantiles(states))
            assert sum(shown) == shown_before  # the second time, every state's quantiles were kept ones
            replayed += 16
    assert storage.kept.shape == (2, 40, 6, 4)
    assert 0 < sum(shown) < 0.8 * replayed  # states replayed again were not shown again


def test_frames_are_stored_once():
    replay = ReplayBuffer(8, 80_000, 3, 0.99, np.random.default_rng(0))
    per_transition = sum(a.nbytes for a in (replay.frames, replay.actions, replay.rewards,
                                            replay.terminal, replay.first)) / 80_000
    assert per_transition < 7_500


def test_sum_tree_draws_in_proportion_to_priority():
    tree = SumTree(5)
    tree.set(np.arange(5), np.array([1.0, 0.0, 3.0, 0.5, 0.5]))
    tree.set(np.array([3, 3]), np.array([2.0, 2.0]))  # an item listed twice
    assert tree.total() == pytest.approx(6.5)
    # the running sums are 1, 1, 4, 6, 6.5: item 1 (priority 0) is never found
    assert list(tree.find(np.array([0.0, 0.99, 1.0, 3.99, 4.0, 5.99, 6.0, 6.49]))) == [0, 0, 2, 2, 3, 3, 4, 4]
    draws = tree.find(np.random.default_rng(0).random(40_000) * tree.total())
    frequencies = np.bincount(draws, minlength=5) / len(draws)
    np.testing.assert_allclose(frequencies, np.array([1.0, 0.0, 3.0, 2.0, 0.5]) / 6.5, atol=0.01)


def test_prioritized_replay_draws_only_what_uniform_replay_can():
    """Every slot with a priority is one that uniform sampling may return, and the other way round."""
    capacity, n_step = 50, 3
    uniform, _ = collect(capacity, 130, n_step=n_step, seed=4)
    prioritized, _ = collect(capacity, 130, n_step=n_step, seed=4, kind="prioritized")
    full = uniform.size == uniform.capacity
    assert full and uniform.pos == prioritized.pos
    reachable = set()
    for g in range(2):
        for offset in range(atari_model.STACK - 1, uniform.size - n_step):
            slot = (uniform.pos + offset) % uniform.capacity
            if uniform.n_step_returns(np.array([g]), np.array([slot]))[2][0]:
                reachable.add((g, slot))
    items = np.arange(2 * uniform.capacity)
    with_priority = {tuple(divmod(int(i), uniform.capacity)) for i in items[prioritized.priorities.get(items) > 0]}
    assert with_priority == reachable and len(reachable) > 70
    drawn = prioritized.sample(64).where
    assert set(zip(*map(list, drawn))) <= reachable


def test_prioritized_replay_follows_the_losses():
    """A transition with a large loss is drawn far more often, and given a smaller weight."""
    replay, _ = collect(200, 300, seed=5, kind="prioritized")
    items = np.flatnonzero(replay.priorities.get(np.arange(2 * replay.capacity)) > 0)
    where = np.divmod(items, replay.capacity)
    losses = np.full(len(items), 0.01)
    losses[0] = 100.0  # priority 10 against 0.1 each for the others (alpha 0.5)
    replay.update_priorities(where, losses)
    batch = replay.sample(64)
    hard = (batch.where[0] == where[0][0]) & (batch.where[1] == where[1][0])
    share = 10.0 / (10.0 + 0.1 * (len(items) - 1))
    assert abs(hard.mean() - share) < 2 / 64  # stratified draws: within one of the expected count
    assert batch.weights[hard].max() == pytest.approx((10.0 / 0.1) ** -0.5, rel=1e-3)
    assert replay.largest == pytest.approx(10.0, rel=1e-3)  # what new transitions will get


def test_prioritized_replay_can_wrap_a_filled_buffer():
    """Switching a run to prioritized replay keeps its transitions: each that uniform replay could
    draw gets priority 1, as a buffer prioritized from the start gives them before any update."""
    uniform, _ = collect(50, 130, seed=4)
    from_start, _ = collect(50, 130, seed=4, kind="prioritized")
    wrapped = PrioritizedReplay(uniform, 0.5, 0.5)
    items = np.arange(2 * uniform.capacity)
    np.testing.assert_array_equal(wrapped.priorities.get(items), from_start.priorities.get(items))
    assert wrapped.storage is uniform and wrapped.size == uniform.size


@pytest.mark.parametrize("steps", [50, 130])  # a buffer not yet full, and one that has wrapped around
def test_a_kept_buffer_reads_back_as_it_was(tmp_path, steps):
    """training/replay_file: what a stop writes, a resume reads back: the same slots and the same
    draws; a buffer of another checkpoint or shape, or a damaged one, is refused (refill)."""
    from training import replay_file

    replay, _ = collect(capacity=100, steps=steps, kind="prioritized")
    progress = {"step": 1234, "updates": 56}
    assert replay_file.save(str(tmp_path), replay, progress) == 2 * min(steps, 100)
    storage = replay.storage
    fresh = lambda capacity=100: ReplayBuffer(2, capacity * 2, 3, 0.9, np.random.default_rng(9))
    again = fresh()
    assert replay_file.load(str(tmp_path), again, progress) == 2 * min(steps, 100)
    for field in replay_file.FIELDS:
        assert np.array_equal(getattr(again, field), getattr(storage, field))
    assert (again.pos, again.size) == (storage.pos, storage.size)
    storage.rng = np.random.default_rng(9)
    drawn, redrawn = storage.sample(16), again.sample(16)
    assert np.array_equal(drawn.states, redrawn.states) and np.array_equal(drawn.returns, redrawn.returns)

    for other, message in ((dict(progress, step=1300), "is of step 1234, the checkpoint of step 1300"),
                           (dict(progress, updates=57), "is of step 1234")):
        buffer = fresh()
        assert replay_file.load(str(tmp_path), buffer, other) == 0 and buffer.size == 0
    assert replay_file.load(str(tmp_path), fresh(capacity=50), progress) == 0
    frames = tmp_path / replay_file.FOLDER / "frames.npy"
    frames.write_bytes(frames.read_bytes()[:1000])  # cut short
    buffer = fresh()
    assert replay_file.load(str(tmp_path), buffer, progress) == 0 and buffer.size == 0 and not buffer.frames.any()
    (tmp_path / replay_file.FOLDER / "manifest.json").unlink()
    assert replay_file.load(str(tmp_path), fresh(), progress) == 0


def test_kept_buffer_messages(tmp_path, capsys):
    from training import replay_file

    replay, _ = collect(capacity=20, steps=30)
    replay_file.save(str(tmp_path), replay, {"step": 10, "updates": 1})
    replay_file.load(str(tmp_path), ReplayBuffer(2, 40, 3, 0.9, np.random.default_rng(0)), {"step": 20, "updates": 2})
    err = capsys.readouterr().err
    assert "is of step 10, the checkpoint of step 20 (the run was not stopped cleanly after it): refilling" in err
    replay_file.load(str(tmp_path), ReplayBuffer(2, 40, 3, 0.9, np.random.default_rng(0)), {"step": 10, "updates": 1})
    assert "40 transitions read back" in capsys.readouterr().err
    (tmp_path / "blocked").write_text("a file where the folder would go")
    assert replay_file.save(str(tmp_path / "blocked"), replay, {"step": 10, "updates": 1}) == 0
    assert "could not be written" in capsys.readouterr().err


def test_a_kept_buffer_damaged_inside_its_data_or_manifest_is_refilled(tmp_path, capsys):
    """Each field's checksum is kept in the manifest: bytes changed inside a file's data (its
    header intact) are found, and so is a manifest field of the wrong type; either way the
    resume refills and says why."""
    import json

    from training import replay_file

    replay, _ = collect(capacity=50, steps=80)
    progress = {"step": 10, "updates": 1}
    replay_file.save(str(tmp_path), replay, progress)
    fresh = lambda: ReplayBuffer(2, 100, 3, 0.9, np.random.default_rng(0))
    frames = tmp_path / replay_file.FOLDER / "frames.npy"
    data = bytearray(frames.read_bytes())
    data[-5000:-4000] = bytes(np.random.default_rng(1).integers(0, 256, 1000, dtype=np.uint8))
    frames.write_bytes(bytes(data))
    buffer = fresh()
    assert replay_file.load(str(tmp_path), buffer, progress) == 0 and buffer.size == 0 and not buffer.frames.any()
    assert "frames.npy does not match its checksum): refilling" in capsys.readouterr().err

    replay_file.save(str(tmp_path), replay, progress)
    manifest_path = tmp_path / replay_file.FOLDER / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    assert set(manifest["sha256"]) == set(replay_file.FIELDS)
    for damage in ({"pos": "12"}, {"size": 3.5}, {"sha256": None}, {"capacity": None}):
        manifest_path.write_text(json.dumps(dict(manifest, **damage)))
        assert replay_file.load(str(tmp_path), fresh(), progress) == 0
        assert "has a damaged manifest: refilling" in capsys.readouterr().err
    # a buffer kept by the version before checksums is still read back
    manifest_path.write_text(json.dumps({k: v for k, v in manifest.items() if k != "sha256"}
                                        | {"format": replay_file.WITHOUT_CHECKSUMS}))
    assert replay_file.load(str(tmp_path), fresh(), progress) == 100


def test_a_buffer_that_memory_or_the_disk_cannot_hold_is_refused_at_the_start(tmp_path, monkeypatch):
    from training import replay_file

    replay_file.check_room(str(tmp_path), 4000, "on")  # 28 MB: fits
    monkeypatch.setattr(replay_file, "available_memory", lambda: 8 * 2**30)  # a laptop with 8 GB
    with pytest.raises(Exception) as refused:
        replay_file.check_room(str(tmp_path), 1_000_000, "off")
    message = str(refused.value)
    assert "--buffer-size 1000000: the replay buffer needs 6.6 GiB" in message
    fits = int(message.split("use --buffer-size ")[1].split()[0])
    assert 800_000 < fits < 1_000_000 and fits % 10_000 == 0
    replay_file.check_room(str(tmp_path), fits, "off")  # what it names is accepted
    monkeypatch.setattr(replay_file, "available_memory", lambda: 64 * 2**30)
    monkeypatch.setattr(replay_file.shutil, "disk_usage", lambda path: type("Usage", (), {"free": 10**9})())
    with pytest.raises(Exception, match="--keep-replay on: the kept buffer needs 7.1 GB on the disk"):
        replay_file.check_room(str(tmp_path), 1_000_000, "on")
    replay_file.check_room(str(tmp_path), 1_000_000, "off")
