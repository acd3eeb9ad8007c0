"""``microdreamer report``: one self-contained HTML page of runs and benchmark results.

A lab compares runs by looking, not by reading JSONL: this module turns run folders
(``runs/<name>/``, see :mod:`microdreamer.runs`) and benchmark result JSONs
(``benchmarks/results/NAME.json``) into a single HTML file that opens anywhere, offline,
and can be mailed as is: every figure is an embedded base64 PNG, every GIF a data URI.

Sections (each has an ``id`` so a test, or a link, can find it):

* ``learning-curves``  greedy eval success vs env steps and vs wall time; seeds of one
  config are drawn as their mean with a min-max band (and faint seed lines);
* ``success``          per config and run: final and best success, steps to 90%,
  collisions, steps to target; the training runs recorded inside benchmark results;
* ``benchmarks``       each benchmark's ``headline`` as a table, beside its own figure;
* ``training-ratio``   success vs steps per training ratio and steps to 90% per ratio
  (``training_ratio.json``, or its PNG);
* ``trajectories``     a few greedy episodes of each run's best checkpoint, drawn over
  the chip's free-space mask;
* ``episodes``         GIFs of one reached and one failed episode of those rollouts;
* ``machine`` and ``commands``  where the numbers come from and how to reproduce them.

Bad input (a missing path, a folder with nothing usable, a JSON that is not a benchmark
result, an output folder that does not exist) raises :class:`ReportError` before anything
is written; ``microdreamer report`` prints it as one ``error: ...`` line, exit status 2.
"""

from microdreamer.report.inputs import ReportError, collect_inputs
from microdreamer.report.page import build_report, train_command

__all__ = ["ReportError", "build_report", "collect_inputs", "train_command"]
