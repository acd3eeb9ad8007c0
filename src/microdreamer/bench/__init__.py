"""The real bench: camera, function generators, PZT switch, safety, Algorithm 1, twin.

One module per concern:

* :mod:`.camera`    frame sources (OpenCV capture, video files, image folders,
                    Micro-Manager) behind ``read() -> (frame, timestamp)``
* :mod:`.generator` SCPI over PyVISA, one command table per family (Tektronix AFG3000,
                    Keysight 33500)
* :mod:`.switch`    the serial relay board (protocol and Arduino sketch in ``arduino/``)
                    or one generator channel per PZT, behind ``set(pzt, freq_hz, vpp)``
* :mod:`.safety`    limits that clamp every command; outputs off on exit, exception,
                    SIGINT, SIGTERM and a watchdog
* :mod:`.config`    the bench YAML, validated before anything is opened
* :mod:`.session`   opens a bench (or its twin) from the config, shared per process
* :mod:`.env`       the Gymnasium env of the paper's Algorithm 1 (``microdreamer/Bench-v0``)
* :mod:`.twin`      the digital twin: the simulator behind the same interfaces
* :mod:`.cli`       ``microdreamer bench check | run | train``
"""

from .config import BenchConfig, BenchConfigError, load_bench_config
from .safety import LimitError, Limits, SafetyGuard

__all__ = ["BenchConfig", "BenchConfigError", "LimitError", "Limits", "SafetyGuard",
           "load_bench_config"]
