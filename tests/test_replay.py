"""Replay: sampling, persistence, crash recovery, eviction, recency, seeding, errors."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from microdreamer.replay import Replay, ReplayError


def make_step(i: int, env: int = 0, episode_len: int = 10, discrete: bool = True) -> dict:
    """Step ``i`` of an env whose episodes last ``episode_len`` steps; ``count`` = i."""
    return {
        "image": np.full((8, 8, 3), i % 256, np.uint8),
        "agent_xy": np.array([i, env], np.float32),
        "count": np.int64(i),
        "env": np.int64(env),
        "action": np.int64(i % 4) if discrete else np.array([0.5, -0.5], np.float32),
        "reward": np.float32(i),
        "is_first": np.bool_(i % episode_len == 0),
        "is_terminal": np.bool_(i % episode_len == episode_len - 1),
    }


def fill(replay: Replay, n: int, envs: int = 1, **kw) -> None:
    for i in range(n):
        for e in range(envs):
            replay.add(make_step(i, e, **kw), env_index=e)


def test_sample_shapes_and_dtypes():
    r = Replay(None, chunk_size=16, batch_length=12)
    fill(r, 40)
    b = r.sample(5)
    assert b["image"].shape == (5, 12, 8, 8, 3) and b["image"].dtype == np.uint8
    assert b["agent_xy"].shape == (5, 12, 2) and b["agent_xy"].dtype == np.float32
    assert b["action"].shape == (5, 12) and b["action"].dtype == np.int64
    assert b["reward"].dtype == np.float32 and b["is_first"].dtype == bool
    assert r.sample(3, length=7)["count"].shape == (3, 7)

    r2 = Replay(None, chunk_size=16, batch_length=4)
    fill(r2, 10, discrete=False)
    b2 = r2.sample(2)
    assert b2["action"].shape == (2, 4, 2) and b2["action"].dtype == np.float32
    # Python scalars are fine: float reward is stored as float32, bool flags as bool.
    r3 = Replay(None, chunk_size=4, batch_length=2)
    for i in range(3):
        r3.add({"x": [1.0, 2.0], "action": 1, "reward": 0.5, "is_first": i == 0,
                "is_terminal": False})
    b3 = r3.sample(2)
    assert b3["x"].dtype == np.float32 and b3["reward"].dtype == np.float32


def test_windows_contiguous_across_chunks_within_one_env():
    r = Replay(None, chunk_size=8, batch_length=20, seed=1)
    fill(r, 50, envs=3)
    b = r.sample(200)
    counts, envs = b["count"], b["env"]
    assert (np.diff(counts, axis=1) == 1).all()  # consecutive steps, chunk borders included
    assert (envs == envs[:, :1]).all()  # one env's stream per window
    assert (b["image"][:, :, 0, 0, 0] == counts % 256).all()
    assert (counts[:, -1] <= 49).all() and (counts[:, 0] >= 0).all()
    crosses = (counts[:, 0] // 8) != (counts[:, -1] // 8)
    assert crosses.all()  # 20 > 8: every window spans chunks


def test_uniform_over_all_valid_starts():
    r = Replay(None, chunk_size=4, batch_length=5, seed=0)
    fill(r, 20)  # 16 valid starts
    starts = r.sample(4000)["count"][:, 0]
    hist = np.bincount(starts, minlength=16)
    assert len(hist) == 16 and hist.min() > 0
    assert hist.max() / hist.min() < 1.6  # 250 expected each


def test_respect_episodes():
    r = Replay(None, chunk_size=8, batch_length=6, seed=0)
    fill(r, 60, envs=2, episode_len=10)
    crossing = r.sample(2000, respect_episodes=False)["is_first"][:, 1:].any(axis=1)
    assert crossing.any()  # default (DreamerV3): windows may span episode boundaries
    b = r.sample(2000, respect_episodes=True)
    assert not b["is_first"][:, 1:].any()
    # Valid starts per 10-step episode: offsets 0..4, all of which appear.
    assert set(np.unique(b["count"][:, 0] % 10)) == {0, 1, 2, 3, 4}
    r2 = Replay(None, chunk_size=8, batch_length=6, respect_episodes=True)
    fill(r2, 30, episode_len=5)  # episodes shorter than the window
    with pytest.raises(ReplayError, match="without an episode start"):
        r2.sample(2)
    assert r2.sample(2, respect_episodes=False)["count"].shape == (2, 6)


def test_not_enough_data_error():
    r = Replay(None, chunk_size=8, batch_length=10)
    fill(r, 9, envs=2)
    # 18 steps in all, yet no env's stream holds a 10-step window
    assert len(r) == 18 and not r.holds_window()
    with pytest.raises(ReplayError, match="windows of 10 steps"):
        r.sample(1)
    fill(r, 1, envs=1)  # env 0's tenth step (its count restarts: any step will do)
    assert r.holds_window() and r.sample(1)["agent_xy"].shape[:2] == (1, 10)
    assert not r.holds_window(11)


def test_add_batch_matches_add():
    r = Replay(None, chunk_size=8, batch_length=5)
    for i in range(12):
        steps = [make_step(i, e) for e in range(3)]
        r.add_batch({k: np.stack([s[k] for s in steps]) for k in steps[0]})
    assert len(r) == 36 and r.num_steps_added == 36
    b = r.sample(50)
    assert (b["env"] == b["agent_xy"][..., 1]).all()
    assert (np.diff(b["count"], axis=1) == 1).all()


def test_errors_name_the_key():
    r = Replay(None, chunk_size=8)
    r.add(make_step(0))
    bad = make_step(1)
    bad["image"] = np.zeros((8, 8), np.uint8)
    with pytest.raises(ReplayError, match=r"'image'.*shape"):
        r.add(bad)
    bad = make_step(1)
    bad["count"] = np.float32(1.5)
    with pytest.raises(ReplayError, match=r"'count'.*dtype"):
        r.add(bad)
    bad = make_step(1)
    del bad["reward"]
    with pytest.raises(ReplayError, match="missing \\['reward'\\]"):
        r.add(bad)
    with pytest.raises(ReplayError, match="is_first"):
        Replay(None).add({"x": 1.0})
    assert len(r) == 1  # failed adds leave nothing behind


def test_persistence_round_trip(tmp_path):
    d = tmp_path / "replay"
    r = Replay(d, chunk_size=8, batch_length=5)
    fill(r, 30, envs=2)
    r.close()  # partial chunks become chunk files, logs go away
    assert not list(d.glob("*.wal")) and len(list(d.glob("*.npz"))) == 8
    r2 = Replay.load(d, chunk_size=8, batch_length=5)
    assert len(r2) == 60 and r2.num_steps_added == 60
    b = r2.sample(100)
    assert (np.diff(b["count"], axis=1) == 1).all()
    # Continue the run: new steps open new streams and the step counter carries on.
    fill(r2, 10, envs=2)
    assert len(r2) == 80 and r2.num_steps_added == 80
    r2.close()
    r3 = Replay.load(d, chunk_size=8, batch_length=5)
    assert len(r3) == 80 and r3.stats()["streams"] == 4
    with pytest.raises(FileNotFoundError):
        Replay.load(tmp_path / "nope")


def test_load_without_close_reads_logs(tmp_path):
    d = tmp_path / "replay"
    for durable in (True, False):
        r = Replay(d, chunk_size=8, durable=durable)
        fill(r, 13, envs=2)  # one full chunk and 5 logged steps per env
        r.flush()
        assert len(list(d.glob("*.wal"))) == 2
        del r  # no close(): as after a crash (the lock dies with the object/process)
    r2 = Replay.load(d, chunk_size=8)
    assert len(r2) == 52
    data = r2.sample(200, length=13)
    assert (np.diff(data["count"], axis=1) == 1).all() and (data["count"][:, 0] == 0).all()


def test_torn_and_corrupt_log_records_are_dropped(tmp_path):
    d = tmp_path / "replay"
    r = Replay(d, chunk_size=100)
    fill(r, 10)
    (wal,) = d.glob("*.wal")
    del r
    raw = wal.read_bytes()
    (header_len,) = struct.unpack("<I", raw[8:12])  # after the 8-byte magic
    record = (len(raw) - 12 - header_len) // 10
    wal.write_bytes(raw + raw[-record // 2 :])  # half a record: a torn write
    assert len(Replay(d, chunk_size=100)) == 10
    (chunk,) = d.glob("*.npz")
    chunk.unlink()
    bad = bytearray(raw)
    bad[-record - 20] ^= 0xFF  # flip a byte in record 9: stop before it
    wal.write_bytes(bytes(bad))
    assert len(Replay(d, chunk_size=100)) == 8


def test_directory_is_locked_while_open(tmp_path):
    r = Replay(tmp_path, chunk_size=8)
    with pytest.raises(ReplayError, match="in use"):
        Replay(tmp_path, chunk_size=8)
    r.close()
    Replay(tmp_path, chunk_size=8).close()


CRASH_SCRIPT = textwrap.dedent(
    """
    import sys
    import numpy as np
    from microdreamer.replay import Replay
    r = Replay(sys.argv[1], chunk_size=16)
    i = 0
    while True:
        for e in range(2):
            r.add({"image": np.full((16, 16, 3), i % 256, np.uint8),
                   "count": np.int64(i), "is_first": np.bool_(i % 7 == 0)}, env_index=e)
            print(2 * i + e + 1, flush=True)  # number of add() calls that returned
        i += 1
    """
)


def test_kill_9_loses_at_most_the_step_in_flight(tmp_path):
    d = tmp_path / "replay"
    script = tmp_path / "writer.py"
    script.write_text(CRASH_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")}
    previous = 0
    for target in (37, 64):  # mid-chunk, and right at a chunk border
        proc = subprocess.Popen([sys.executable, str(script), str(d)], stdout=subprocess.PIPE,
                                text=True, env=env)
        returned = 0
        for line in proc.stdout:
            returned = int(line)
            if returned >= target:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        for line in proc.stdout:  # lines already printed before the kill
            returned = max(returned, int(line))
        r = Replay.load(d, chunk_size=16)
        new = r.stats()["steps_added"]
        r.close()
        # Everything acknowledged is there; at most the one step in flight beyond it.
        assert returned <= new - previous <= returned + 1, (returned, new, previous)
        previous = new
    r = Replay.load(d, chunk_size=16)
    b = r.sample(300, length=16)
    assert (np.diff(b["count"], axis=1) == 1).all()
    assert len(r) == previous


def test_eviction_drops_oldest_chunks_and_files(tmp_path):
    d = tmp_path / "replay"
    r = Replay(d, capacity=40, chunk_size=8, batch_length=4)
    fill(r, 100, envs=2)
    assert len(r) <= 40
    files = sorted(d.glob("*.npz"))
    assert len(files) * 8 <= 40
    b = r.sample(500)
    assert b["count"].min() >= 100 - 40  # the oldest data is gone
    assert r.num_steps_added == 200
    r.close()
    r2 = Replay.load(d, capacity=16, chunk_size=8, batch_length=4)  # a smaller capacity
    assert len(r2) <= 16 and len(list(d.glob("*.npz"))) == r2.stats()["chunks"]
    assert r2.sample(50)["count"].min() >= 100 - 16


def test_recency_weighting_prefers_new_data():
    def mean_start(recency: float) -> float:
        r = Replay(None, chunk_size=50, batch_length=1, recency=recency, seed=3)
        fill(r, 1000)
        return float(r.sample(4000)["count"][:, 0].mean())

    uniform, recent = mean_start(0.0), mean_start(3.0)
    assert abs(uniform - 499.5) < 25
    # p(t) ~ exp(-3 (t_new - t) / 1000): mean of a truncated exponential, ~ 1000 - 1000/3 + ..
    expected = 999 - 1000 * (1 / 3 - np.exp(-3) / (1 - np.exp(-3)))
    assert abs(recent - expected) < 25, (recent, expected)


def test_seed_from_other_run(tmp_path):
    src = tmp_path / "sim"
    with Replay(src, chunk_size=8) as r:
        fill(r, 20, envs=2)
    dst = Replay(tmp_path / "bench", chunk_size=8, batch_length=5, recency=0.0)
    fill(dst, 10)
    assert dst.seed_from(src) == 40
    assert dst.seed_from(src) == 0  # idempotent
    assert len(dst) == 50 and dst.num_steps_added == 10
    assert len(list(src.glob("*.npz"))) == 6  # the source is left untouched
    dst.close()
    again = Replay.load(tmp_path / "bench", chunk_size=8, capacity=12)
    # Seeded data is the oldest: a small capacity evicts it first and keeps our own steps.
    assert len(again) == 10 and again.stats()["streams"] == 1
    other = tmp_path / "other"
    with Replay(other, chunk_size=8) as r:
        r.add({"image": np.zeros((8, 8, 3), np.uint8), "is_first": True})
    with pytest.raises(ReplayError, match="keys"):
        again.seed_from(other)


def test_add_while_sampling_from_another_thread():
    r = Replay(None, chunk_size=16, capacity=400, batch_length=8)
    fill(r, 20)
    errors = []

    def learner():
        try:
            for _ in range(200):
                b = r.sample(4)
                assert (np.diff(b["count"], axis=1) == 1).all()
        except Exception as e:  # reported to the main thread
            errors.append(e)

    t = threading.Thread(target=learner)
    t.start()
    for i in range(20, 2000):
        r.add(make_step(i))
    t.join()
    assert not errors and len(r) <= 400


def test_log_left_beside_its_chunk_file_is_not_read_twice(tmp_path):
    # A crash after a full chunk was renamed into place but before its log was deleted.
    r = Replay(tmp_path, chunk_size=8)
    fill(r, 5)
    (wal,) = tmp_path.glob("*.wal")
    saved = wal.read_bytes()
    fill(r, 3)  # completes the chunk: chunk file written, log deleted
    assert not wal.exists()
    del r
    wal.write_bytes(saved)
    r2 = Replay(tmp_path, chunk_size=8)
    assert len(r2) == 8 and not wal.exists()
