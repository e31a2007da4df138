"""Ball tracking: mocap frames, the reward over mocap timestamps, automatic corruption checks.

Sources of frames ([thesis] 5.4: OptiTrack tracks the balls):
    NatNetSource   OptiTrack Motive through the `natnet` package (one rigid body per ball)
    ReplaySource   recorded frames from a JSON-lines file (tests/data/hardware/*.jsonl)
and the sim backend makes its own frames from the simulated ball positions (`Track`).

A `Track` holds frames in the mocap's clock, shifted so that t = 0 is the start of the
trajectory (the detected release, [thesis] 5.4). The reward is computed from these timestamps,
never from message arrival times (`juggling_duration`).

`python -m envs.hardware.tools.record OUT.jsonl` writes frames of a simulated rollout in the
replay format (how tests/data/hardware was made); it lives there so that this module imports
no backend.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

N_BALLS = 2


@dataclass
class Track:
    """Mocap frames: t [m] (s, mocap clock, 0 = trajectory start), pos [m, 2, 3] (m, world
    frame), valid [m, 2] (the ball was tracked in that frame), frame [m] (mocap frame numbers)."""

    t: np.ndarray
    pos: np.ndarray
    valid: np.ndarray
    frame: np.ndarray

    def __post_init__(self):
        self.t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        m = self.t.shape[0]
        self.pos = np.asarray(self.pos, dtype=np.float64).reshape(m, N_BALLS, 3)
        self.valid = np.asarray(self.valid, dtype=bool).reshape(m, N_BALLS)
        self.frame = np.asarray(self.frame, dtype=np.int64).reshape(m)

    def to_dict(self) -> dict:
        return {"t": self.t, "pos": self.pos, "valid": self.valid, "frame": self.frame}

    @classmethod
    def from_dict(cls, d: dict) -> "Track":
        return cls(d["t"], d["pos"], d["valid"], d["frame"])

    def shifted(self, t0: float) -> "Track":
        return Track(self.t - t0, self.pos, self.valid, self.frame)


@dataclass(frozen=True)
class TrackingConfig:
    """Thresholds of the automatic corruption checks ([ours]; thesis 6.2: obvious errors)."""

    max_gap: float = 0.05  # s without a frame, or with a ball untracked, before juggling ended
    release_min_height: float = 1.5  # m: the launcher ball must first be seen above this
    release_window: float = 0.3  # s after the start in which the launcher ball must be seen falling
    release_min_drop: float = 0.05  # m it must fall within that window (3 m free fall: 0.44 m in 0.3 s)
    start_window: float = 0.05  # s at the start in which both balls must be tracked


def juggling_duration(track: Track, threshold: float, time_limit: float) -> float:
    """Seconds of juggling from mocap timestamps ([thesis] 5.3: both balls >= threshold).

    The timestamp of the last frame before the first frame with a tracked ball below the
    threshold (0 if that is the first frame); frames in which a ball is untracked neither end
    nor extend the juggling; frames after `time_limit` are ignored. With the sim's per-step
    frames at t_k = (k + 1) dt this is exactly the simulator's 500 Hz duration.
    """
    t, z, valid = track.t, track.pos[:, :, 2], track.valid
    keep = (t >= 0) & (t <= time_limit + 1e-9)
    t, z, valid = t[keep], z[keep], valid[keep]
    low = (valid & (z < threshold)).any(axis=1)
    good = valid.all(axis=1) & ~low
    end = int(np.argmax(low)) if low.any() else len(t)
    before = np.nonzero(good[:end])[0]
    return float(t[before[-1]]) if before.size else 0.0


def corruption_reasons(track: Track, duration: float, time_limit: float,
                       cfg: TrackingConfig = TrackingConfig()) -> list[str]:
    """The automatic checks of a measured rollout: [] or a list of reasons with details."""
    reasons = []
    t, valid, z = track.t, track.valid, track.pos[:, :, 2]
    if t.size == 0:
        return ["mocap_lost: no frames"]
    start = t <= t[0] + cfg.start_window
    seen = valid[start].any(axis=0)
    if int(seen.sum()) != N_BALLS:
        reasons.append(f"ball_count: {int(seen.sum())} of {N_BALLS} balls tracked in the first "
                       f"{cfg.start_window} s")
    early = (t <= cfg.release_window) & valid[:, 1]
    z2 = z[early, 1]
    if not z2.size or z2[0] < cfg.release_min_height or z2[0] - z2.min() < cfg.release_min_drop:
        reasons.append(f"release_not_detected: the launcher ball was not seen falling from above "
                       f"{cfg.release_min_height} m within {cfg.release_window} s of the start")
    # frames must cover the juggling without gaps; a ball may not stay untracked longer than max_gap
    end = min(duration, time_limit)
    during = t <= end + 1e-9
    tt = np.concatenate([[0.0], t[during]])
    if tt.size > 1 and np.diff(tt).max() > cfg.max_gap + 1e-9:
        k = int(np.argmax(np.diff(tt)))
        reasons.append(f"mocap_lost: no frame between {tt[k]:.3f} s and {tt[k + 1]:.3f} s")
    for b in range(N_BALLS):
        ok_t = t[during & valid[:, b]]
        ok_t = np.concatenate([[0.0], ok_t, [end]])
        gaps = np.diff(ok_t)
        if gaps.size and gaps.max() > cfg.max_gap + 1e-9:
            k = int(np.argmax(gaps))
            reasons.append(f"mocap_lost: ball {b + 1} untracked from {ok_t[k]:.3f} s to {ok_t[k + 1]:.3f} s")
            break
    return reasons


# ----------------------------------------------------------------------------- sources
class FrameSource:
    """A mocap source: start() begins buffering frames, stop() returns them as a Track (mocap
    clock; the caller shifts it to the trajectory start), now() is the mocap clock."""

    def start(self) -> None:
        raise NotImplementedError

    def stop(self) -> Track:
        raise NotImplementedError

    def now(self) -> float:
        raise NotImplementedError

    def latest(self):
        """The newest frame (t, pos [2, 3], valid [2]) or None (used to detect the release)."""
        raise NotImplementedError

    def close(self) -> None:
        pass


def _empty_track() -> Track:
    return Track(np.zeros(0), np.zeros((0, N_BALLS, 3)), np.zeros((0, N_BALLS), bool), np.zeros(0, np.int64))


def frame_from_natnet(frame, ball_ids: tuple[int, int]) -> tuple[float, int, np.ndarray, np.ndarray]:
    """(timestamp, frame number, pos [2, 3], valid [2]) of one natnet.DataFrame.

    Balls are rigid bodies with the ids `ball_ids`; the timestamp is Motive's frame timestamp
    (seconds on the mocap clock, FrameSuffix.timestamp), not the time the packet arrived.
    """
    pos = np.zeros((N_BALLS, 3))
    valid = np.zeros(N_BALLS, dtype=bool)
    for rb in frame.rigid_bodies or ():
        if rb.id_num in ball_ids:
            b = ball_ids.index(rb.id_num)
            pos[b] = rb.pos
            valid[b] = bool(rb.tracking_valid) if rb.tracking_valid is not None else True
    return float(frame.suffix.timestamp), int(frame.prefix.frame_number), pos, valid


class NatNetSource(FrameSource):
    """OptiTrack Motive via natnet.NatNetClient (natnet 0.3.0): frames arrive on its thread."""

    def __init__(self, server_ip: str = "127.0.0.1", local_ip: str = "127.0.0.1",
                 multicast_address: str = "239.255.42.99", command_port: int = 1510,
                 data_port: int = 1511, use_multicast: bool = True, ball_ids=(1, 2),
                 connect_timeout: float = 5.0):
        import natnet

        self.ball_ids = tuple(int(i) for i in ball_ids)
        if len(self.ball_ids) != N_BALLS:
            raise ValueError(f"tracking.ball_ids must name {N_BALLS} rigid bodies, got {ball_ids}")
        self._lock = threading.Lock()
        self._frames: list | None = None
        self._last_t = float("nan")
        self.client = natnet.NatNetClient(server_ip, local_ip, multicast_address, command_port,
                                          data_port, use_multicast)
        self.client.on_data_frame_received_event.handlers.append(self._on_frame)
        self.client.connect(timeout=connect_timeout)
        self.client.run_async()

    def _on_frame(self, frame) -> None:
        rec = frame_from_natnet(frame, self.ball_ids)
        with self._lock:
            self._last_t = rec[0]
            self._last = rec
            if self._frames is not None:
                self._frames.append(rec)

    def now(self) -> float:
        with self._lock:
            return self._last_t

    def latest(self):
        with self._lock:
            rec = getattr(self, "_last", None)
        return None if rec is None else (rec[0], rec[2], rec[3])

    def start(self) -> None:
        with self._lock:
            self._frames = []

    def stop(self) -> Track:
        with self._lock:
            frames, self._frames = self._frames or [], None
        return _track_from_records(frames)

    def close(self) -> None:
        self.client.shutdown()


def _track_from_records(frames) -> Track:
    if not frames:
        return _empty_track()
    return Track([f[0] for f in frames], np.stack([f[2] for f in frames]),
                 np.stack([f[3] for f in frames]), [f[1] for f in frames])


class ReplaySource(FrameSource):
    """Plays recorded frames (JSON lines: {"t", "frame", "pos": [[x, y, z], ...], "valid": [...]}).

    start() begins a recording; stop() returns the frames of the file from its first frame for
    the time elapsed since start() on a clock that `advance()` moves (a backend advances it by
    the executed trajectory's duration), or the whole file with `whole=True`.
    """

    def __init__(self, path: str | Path, whole: bool = True):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"tracking.replay_file: no such file '{self.path}'")
        recs = [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]
        self.track = Track([r["t"] for r in recs], [r["pos"] for r in recs], [r["valid"] for r in recs],
                           [r["frame"] for r in recs])
        self.whole = whole
        self._clock = float(self.track.t[0]) if self.track.t.size else 0.0
        self._start = None

    def now(self) -> float:
        return self._clock

    def advance(self, seconds: float) -> None:
        self._clock += seconds

    def latest(self):
        """Plays the file as a stream: each call returns the next frame and moves the clock to it."""
        i = int(np.searchsorted(self.track.t, self._clock, side="right"))
        if i >= self.track.t.size:
            return None
        self._clock = float(self.track.t[i])
        return self._clock, self.track.pos[i], self.track.valid[i]

    def start(self) -> None:
        self._start = self._clock

    def stop(self) -> Track:
        if self.whole or self._start is None:
            return self.track
        keep = (self.track.t >= self._start) & (self.track.t <= self._clock)
        return Track(self.track.t[keep], self.track.pos[keep], self.track.valid[keep], self.track.frame[keep])


def write_replay(path: str | Path, track: Track) -> None:
    with open(path, "w") as f:
        for k in range(track.t.size):
            f.write(json.dumps({"t": round(float(track.t[k]), 6), "frame": int(track.frame[k]),
                                "pos": np.round(track.pos[k], 5).tolist(),
                                "valid": track.valid[k].tolist()}) + "\n")


def subsample(track: Track, rate: float, start_frame: int = 0) -> Track:
    """Frames at a mocap rate (Hz) from a per-step track: the step nearest each frame time."""
    if track.t.size == 0:
        return track
    dt = float(track.t[1] - track.t[0]) if track.t.size > 1 else float(track.t[0])
    times = np.arange(1, int(np.floor(track.t[-1] * rate + 1e-9)) + 1) / rate
    idx = np.clip(np.round(times / dt).astype(np.int64) - 1, 0, track.t.size - 1)
    return Track(track.t[idx], track.pos[idx], track.valid[idx], start_frame + np.arange(idx.size))
