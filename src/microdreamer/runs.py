"""Run folders: resolved config, metrics (JSONL + TensorBoard), checkpoints, replay, GIFs, plots.

Layout of ``runs/<name>/``::

    config.yaml      the full resolved config of the run
    machine.json     the machine of every start of the run (CPU, ISA, threads, GPU)
    metrics.jsonl    one JSON object per log call: {"step": ..., "time": ..., key: value, ...}
    tb/              TensorBoard event files (the same scalars)
    checkpoints/     ckpt-<step>.pt (the last k kept), best.pt + best.json
    replay/          the persisted replay (see microdreamer.replay)
    gifs/            episode GIFs
    plots/           return and success-rate curves (PNG), rewritten during the run

Every file another process may read while the run goes on (checkpoints, config, plots,
GIFs) is written to a temp file and renamed into place, so a reader or a crash never sees
half a file. Checkpoints are loaded with ``torch.load(weights_only=True)``: they hold only
tensors, numbers, strings and containers of them, never pickled code.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import platform
import re
import shutil
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "CheckpointError",
    "CheckpointManager",
    "MetricsLogger",
    "RunDir",
    "cpu_isa",
    "load_checkpoint",
    "machine_info",
    "plot_curves",
    "read_machines",
    "read_metrics",
    "save_checkpoint",
    "write_gif",
]

_FORMAT = "microdreamer-checkpoint"
_FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint file that is missing, corrupt, truncated or not what was expected."""


def _tmp_path(path: Path) -> Path:
    # Same directory as the target, so os.replace is an atomic rename on one filesystem.
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (no-op where directories cannot be opened)."""
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = _tmp_path(path)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# --------------------------------------------------------------------------------- run dir


#: the CPU features that decide the agent's speed, in the order they matter
ISA_FLAGS = ("amx_tile", "avx512_bf16", "avx512f", "avx2")


def cpu_isa() -> list[str]:
    """The vector extensions of this CPU that decide the agent's speed (AMX and AVX512-BF16
    run bf16 natively; a CPU with AVX-512 only ran the default run 4-5x slower per update,
    and most laptops have AVX2 only); [] where /proc/cpuinfo cannot be read."""
    try:
        flags = next((line.split(":", 1)[1].split() for line in
                      Path("/proc/cpuinfo").read_text().splitlines()
                      if line.startswith("flags")), [])
    except OSError:
        return []
    return [f for f in ISA_FLAGS if f in flags]


def machine_info() -> dict[str, Any]:
    """CPU model, cores, ISA, torch threads, GPU (None without one), Python and platform:
    what a figure needs beside it to be compared."""
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    info: dict[str, Any] = {"cpu": cpu, "cores": os.cpu_count(), "isa": cpu_isa(),
                            "python": platform.python_version(),
                            "platform": platform.platform()}
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
        info["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        info["gpu"] = None
    return info


def read_machines(run_dir: str | Path) -> list[dict[str, Any]]:
    """The machines a run folder's ``machine.json`` lists (oldest first), without touching
    the folder; [] for a run from before the file, or one whose file cannot be read."""
    try:
        data = json.loads((Path(run_dir) / "machine.json").read_text())
    except (OSError, ValueError):
        return []
    return [m for m in data if isinstance(m, dict)] if isinstance(data, list) else []


class RunDir:
    """The folder of one run, with its subfolders created on construction.

    ``RunDir("runs/maze-1")`` creates (or reopens, for a resume) ``runs/maze-1/`` with
    ``tb/``, ``checkpoints/``, ``replay/``, ``gifs/`` and ``plots/``.
    """

    SUBDIRS = ("tb", "checkpoints", "replay", "gifs", "plots")

    def __init__(self, path: str | Path):
        self.path = Path(path)
        for sub in self.SUBDIRS:
            (self.path / sub).mkdir(parents=True, exist_ok=True)

    @staticmethod
    def new_name(prefix: str) -> str:
        """A run name like ``maze-20250101-120000``; ``prefix`` is sanitised for file names."""
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "-", prefix).strip("-") or "run"
        return f"{safe}-{time.strftime('%Y%m%d-%H%M%S')}"

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def config_path(self) -> Path:
        return self.path / "config.yaml"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def machine_path(self) -> Path:
        return self.path / "machine.json"

    def record_machine(self, **extra: Any) -> Path:
        """Append this machine (:func:`machine_info`, with ``extra`` such as the start's
        env step) to ``machine.json``: a resumed run lists every machine it ran on."""
        entries = self.machines()
        entries.append({"started": time.strftime("%Y-%m-%d %H:%M:%S"), **machine_info(),
                        **extra})
        _atomic_write_bytes(self.machine_path, json.dumps(entries, indent=1).encode())
        return self.machine_path

    def machines(self) -> list[dict[str, Any]]:
        """The machines of ``machine.json`` (:func:`read_machines`)."""
        return read_machines(self.path)

    @property
    def tb_dir(self) -> Path:
        return self.path / "tb"

    @property
    def checkpoints_dir(self) -> Path:
        return self.path / "checkpoints"

    @property
    def replay_dir(self) -> Path:
        return self.path / "replay"

    @property
    def gifs_dir(self) -> Path:
        return self.path / "gifs"

    @property
    def plots_dir(self) -> Path:
        return self.path / "plots"

    def write_config(self, config: Any) -> Path:
        """Write the resolved config (a dataclass or a mapping) as ``config.yaml``, atomically."""
        import yaml

        data = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
        text = yaml.safe_dump(_plain(data), sort_keys=False)
        _atomic_write_bytes(self.config_path, text.encode())
        return self.config_path

    def read_config(self) -> dict[str, Any]:
        """The config written by :meth:`write_config`; FileNotFoundError names the file."""
        import yaml

        if not self.config_path.is_file():
            raise FileNotFoundError(f"{self.config_path} not found: is {self.path} a run folder?")
        return yaml.safe_load(self.config_path.read_text()) or {}

    def logger(self, tensorboard: bool = True) -> MetricsLogger:
        """A MetricsLogger appending to this run's ``metrics.jsonl`` (and ``tb/``)."""
        return MetricsLogger(self.metrics_path, self.tb_dir if tensorboard else None)

    def checkpoints(self, keep_last: int = 3, mode: str = "max") -> CheckpointManager:
        """A CheckpointManager over this run's ``checkpoints/``."""
        return CheckpointManager(self.checkpoints_dir, keep_last=keep_last, mode=mode)


def _plain(x: Any) -> Any:
    """Config values as YAML-safe builtins (tuples, paths and numpy scalars included)."""
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, np.generic):
        return x.item()
    return x


# --------------------------------------------------------------------------------- metrics


def _scalar(v: Any) -> float | int | bool | str | None:
    """A JSON-safe scalar; NaN and inf become None (JSON has no NaN), tensors become floats."""
    if isinstance(v, bool | str) or v is None:
        return v
    if isinstance(v, int):
        return v
    try:
        f = float(v)  # numpy scalars, 0-d arrays, 0-d tensors
    except (TypeError, ValueError):
        return str(v)
    if isinstance(v, np.integer):
        return int(v)
    return f if math.isfinite(f) else None


class MetricsLogger:
    """Appends metrics to a JSONL file (flushed on every call) and to TensorBoard.

    ``log(step, {"eval/return": 3.2, "eval/success_rate": 0.9})`` writes one line
    ``{"step": step, "time": unix_time, "eval/return": 3.2, ...}``. Non-finite values are
    written as ``null`` in JSON and skipped in TensorBoard. TensorBoard is imported on the
    first call only (it is slow to import); ``tb_dir=None`` disables it.
    """

    def __init__(self, path: str | Path, tb_dir: str | Path | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tb_dir = Path(tb_dir) if tb_dir is not None else None
        self._tb = None
        # A run killed mid-write may have left a partial last line: start on a fresh line.
        needs_newline = False
        if self.path.exists() and self.path.stat().st_size > 0:
            with open(self.path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                needs_newline = f.read(1) != b"\n"
        self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 (kept open)
        if needs_newline:
            self._file.write("\n")

    def log(self, step: int, metrics: Mapping[str, Any]) -> None:
        """Append one record of ``metrics`` at env step ``step``."""
        record = {"step": int(step), "time": round(time.time(), 3)}
        record.update({str(k): _scalar(v) for k, v in metrics.items()})
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if self.tb_dir is not None:
            if self._tb is None:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(log_dir=str(self.tb_dir))
            for k, v in record.items():
                is_number = isinstance(v, int | float) and not isinstance(v, bool)
                if k not in ("step", "time") and is_number:
                    self._tb.add_scalar(k, v, global_step=int(step))
            self._tb.flush()

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self) -> MetricsLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Records of a metrics JSONL file; unreadable lines (a run killed mid-write) are skipped."""
    path = Path(path)
    if not path.exists():
        return []
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            with contextlib.suppress(json.JSONDecodeError):
                records.append(json.loads(line))
    return records


# ----------------------------------------------------------------------------- checkpoints


def _to_weights_only(x: Any, where: str = "state") -> Any:
    """Numpy arrays to tensors, numpy scalars to numbers; everything else must be safe."""
    import torch

    if isinstance(x, torch.Tensor | str | bytes | bool | int | float) or x is None:
        return x
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Mapping):
        return {k: _to_weights_only(v, f"{where}[{k!r}]") for k, v in x.items()}
    if isinstance(x, list | tuple):
        items = [_to_weights_only(v, f"{where}[{i}]") for i, v in enumerate(x)]
        return items if isinstance(x, list) else tuple(items)
    raise TypeError(
        f"{where} is a {type(x).__name__}, which a weights_only checkpoint cannot hold; "
        "store tensors, numbers, strings, lists or dicts of them"
    )


def save_checkpoint(path: str | Path, state: Mapping[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (temp file, fsync, rename) with ``torch.save``.

    Numpy arrays become tensors. The file is a dict ``{"format", "version", "state"}`` so that
    ``load_checkpoint`` can tell a microdreamer checkpoint from any other torch file.
    """
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": _FORMAT,
        "version": _FORMAT_VERSION,
        "saved_at": time.time(),
        "state": _to_weights_only(dict(state)),
    }
    tmp = _tmp_path(path)
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # only left over if something above failed
    _fsync_dir(path.parent)
    return path


def _unreadable_message(path: Path, err: Exception) -> str:
    """Why ``torch.load(weights_only=True)`` refused ``path``, in one sentence of our own."""
    import pickle
    import zipfile

    fix = "delete it to fall back to an older checkpoint in the same folder"
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        return f"checkpoint {path} cannot be read ({e.strerror or e})"
    if size == 0:
        reason = "the file is empty"
    elif not zipfile.is_zipfile(path):
        reason = (f"an incomplete zip archive of {size} bytes: its write was cut short"
                  if head.startswith(b"PK") else
                  f"{size} bytes that are not a torch checkpoint archive")
    elif isinstance(err, pickle.UnpicklingError):
        return (f"checkpoint {path} holds objects other than tensors, numbers, strings and "
                "containers of them, which microdreamer never unpickles (it could run code): "
                "saved by another program?")
    else:
        reason = f"a damaged archive: {type(err).__name__}"
    return f"checkpoint {path} is corrupt or truncated ({reason}); {fix}"


def load_checkpoint(
    path: str | Path, map_location: Any = "cpu", required: Iterable[str] = ()
) -> dict[str, Any]:
    """The state saved by :func:`save_checkpoint`, loaded with ``weights_only=True``.

    Raises CheckpointError naming the file if it is missing, corrupt or truncated, not a
    microdreamer checkpoint, or lacks any of the ``required`` top-level keys.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # zip, unpickling and EOF errors all mean an unusable file
        # One sentence of our own: torch's messages are long and suggest retrying with
        # weights_only=False, which would run whatever code the file holds.
        raise CheckpointError(_unreadable_message(path, e)) from None
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        raise CheckpointError(f"{path} is not a microdreamer checkpoint (no '{_FORMAT}' header)")
    if payload.get("version", 0) > _FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {payload['version']}, newer than this "
            f"microdreamer understands ({_FORMAT_VERSION}); upgrade microdreamer"
        )
    state = payload["state"]
    missing = sorted(set(required) - set(state))
    if missing:
        raise CheckpointError(
            f"checkpoint {path} lacks {missing} (has {sorted(state)}): saved by another program?"
        )
    return state


class CheckpointManager:
    """Checkpoints of one run: ``ckpt-<step>.pt`` (the last ``keep_last``) and ``best.pt``.

    ``save(state, step, score)`` writes a checkpoint, removes the oldest beyond
    ``keep_last``, and copies it to ``best.pt`` when ``score`` beats the best so far
    (``mode="max"``: higher is better, ``"min"``: lower). The best score is kept in
    ``best.json`` so it survives a resume.
    """

    _PATTERN = re.compile(r"^ckpt-(\d+)\.pt$")

    def __init__(self, directory: str | Path, keep_last: int = 3, mode: str = "max"):
        if keep_last < 1:
            raise ValueError(f"keep_last must be >= 1, got {keep_last}")
        if mode not in ("max", "min"):
            raise ValueError(f"mode must be 'max' or 'min', got {mode!r}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.keep_last = keep_last
        self.mode = mode
        for tmp in self.directory.glob(".*.tmp"):  # left by a crash during a save
            tmp.unlink(missing_ok=True)

    def checkpoints(self) -> list[Path]:
        """Step checkpoints, oldest first."""
        found = []
        for p in self.directory.iterdir():
            m = self._PATTERN.match(p.name)
            if m:
                found.append((int(m.group(1)), p))
        return [p for _, p in sorted(found)]

    def latest(self) -> Path | None:
        """The newest step checkpoint, or None if there is none."""
        found = self.checkpoints()
        return found[-1] if found else None

    @property
    def best_path(self) -> Path:
        return self.directory / "best.pt"

    def best(self) -> Path | None:
        """``best.pt`` if a scored checkpoint was saved, else None."""
        return self.best_path if self.best_path.is_file() else None

    @property
    def best_info(self) -> dict[str, Any] | None:
        """``{"score": ..., "step": ...}`` of ``best.pt``, or None."""
        path = self.directory / "best.json"
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError:
            return None

    def save(self, state: Mapping[str, Any], step: int, score: float | None = None) -> Path:
        """Write ``ckpt-<step>.pt``, prune old ones, update ``best.pt``; returns the path."""
        path = save_checkpoint(self.directory / f"ckpt-{int(step):09d}.pt", state)
        for old in self.checkpoints()[: -self.keep_last]:
            old.unlink(missing_ok=True)
        if score is not None and math.isfinite(float(score)):
            info = self.best_info
            better = (
                info is None
                or info.get("score") is None
                or (float(score) > info["score"] if self.mode == "max" else score < info["score"])
            )
            if better:
                tmp = _tmp_path(self.best_path)
                shutil.copyfile(path, tmp)
                os.replace(tmp, self.best_path)
                record = {"score": float(score), "step": int(step), "source": path.name}
                _atomic_write_bytes(self.directory / "best.json", json.dumps(record).encode())
        return path

    def load_latest(
        self, map_location: Any = "cpu", required: Iterable[str] = ()
    ) -> tuple[Path, dict[str, Any]] | None:
        """``(path, state)`` of the newest checkpoint, or None; CheckpointError if unusable."""
        path = self.latest()
        if path is None:
            return None
        return path, load_checkpoint(path, map_location=map_location, required=required)


# --------------------------------------------------------------------------- plots and GIFs


def plot_curves(
    metrics_jsonl: str | Path,
    out_png: str | Path,
    keys: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Plot return and success-rate curves from a metrics JSONL file into a PNG.

    By default every metric whose name contains ``return`` goes in the top panel and every
    one containing ``success`` in the bottom panel, against ``step`` (env steps); pass
    ``keys`` to choose. Written atomically (it is redrawn during the run) with matplotlib's
    object API and the Agg canvas: no pyplot state, so it is safe from a worker thread.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    records = read_metrics(metrics_jsonl)
    names = sorted({k for r in records for k in r if k not in ("step", "time")})
    if keys is not None:
        names = [k for k in names if k in keys]
    panels = [
        ("return", [k for k in names if "return" in k]),
        ("success rate", [k for k in names if "success" in k]),
    ]
    if keys is not None:
        others = [k for k in keys if not any(k in ks for _, ks in panels)]
        if others:
            panels.append(("value", others))

    fig = Figure(figsize=(7, 2.6 * len(panels)), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (label, ks) in zip(axes, panels, strict=True):
        for k in ks:
            pts = [(r["step"], r[k]) for r in records if r.get(k) is not None and "step" in r]
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax.plot(xs, ys, label=k, marker="." if len(pts) < 30 else None)
        if ax.lines:
            ax.legend(fontsize=8, loc="best")
        else:
            ax.text(0.5, 0.5, "no data yet", ha="center", va="center", transform=ax.transAxes)
        if label == "success rate":
            ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("env steps")
    if title:
        axes[0].set_title(title)
    fig.tight_layout()

    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(out)
    fig.savefig(tmp, format="png")
    os.replace(tmp, out)
    return out


def write_gif(
    frames: Sequence[np.ndarray], path: str | Path, fps: float = 10.0, scale: int = 1
) -> Path:
    """Write ``frames`` (HxWx3 / HxW, uint8 or float in [0, 1]) as a looping GIF, atomically.

    ``scale`` enlarges each pixel to ``scale x scale`` (a 64x64 view is tiny on screen).
    """
    import imageio.v3 as iio

    if len(frames) == 0:
        raise ValueError(f"write_gif({path}): no frames")
    if fps <= 0 or scale < 1:
        raise ValueError(f"write_gif({path}): fps must be > 0 and scale >= 1")
    out = []
    for i, frame in enumerate(frames):
        a = np.asarray(frame)
        if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
            raise ValueError(f"write_gif({path}): frame {i} has shape {a.shape}, expected HxWx3")
        if a.dtype != np.uint8:
            a = np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)
        if a.ndim == 2:
            a = a[..., None]
        if a.shape[2] == 1:
            a = np.repeat(a, 3, axis=2)
        if a.shape[2] == 4:
            a = a[..., :3]
        if scale > 1:
            a = a.repeat(scale, axis=0).repeat(scale, axis=1)
        if out and a.shape != out[0].shape:
            raise ValueError(f"write_gif({path}): frame {i} is {a.shape}, frame 0 {out[0].shape}")
        out.append(a)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    iio.imwrite(tmp, np.stack(out), extension=".gif", duration=1000.0 / fps, loop=0)
    os.replace(tmp, path)
    return path
