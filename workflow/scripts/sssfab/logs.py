"""What a stage tells: its log file, and the few lines that reach the person at the terminal.

A stage script calls :func:`to_file` with its log path first; the library
logs through :mod:`logging` (module loggers named ``sssfab.<module>``). All of
it goes to the log file. The terminal (the stage's original stderr, which
Snakemake shows) gets only what a person must see while the workflow runs:

* warnings (``log.warning``), prefixed with the stage's log file;
* progress of long loops (:class:`Progress`: done/total and the time left, a
  line every :data:`PROGRESS_INTERVAL_S` at most);
* on failure, the error's one-line message (an :class:`sssfab.io.InputError`
  names the file and the field), above Snakemake's pointer to the log.

A stage's process ends itself when the Snakemake process that started it is
gone (killed, for example), instead of computing on for nobody: Snakemake
exports its process id in :data:`WORKFLOW_PID_VARIABLE` (the Snakefile sets
it) and :func:`to_file` watches it.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
import traceback

FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
#: Least seconds between two progress lines on the terminal.
PROGRESS_INTERVAL_S = 5.0
#: The environment variable holding the process id of the workflow's Snakemake process.
WORKFLOW_PID_VARIABLE = "SSSFAB_WORKFLOW_PID"
#: Seconds between two checks that the workflow's process is alive.
WATCH_INTERVAL_S = 1.0
#: The marker of a stage's one-line failure message (on the terminal and as the log's last line).
FAILED = "stage failed:"

_PROGRESS = logging.INFO + 1  # a level of its own, so that the terminal handler lets progress through
logging.addLevelName(_PROGRESS, "PROGRESS")


class _TerminalFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno == _PROGRESS or record.levelno >= logging.WARNING


class _TerminalFormatter(logging.Formatter):
    """Progress as it is; a warning or error with its level and the log file to read on."""

    def __init__(self, path):
        super().__init__()
        self.path = path

    def format(self, record: logging.LogRecord) -> str:
        message = record.getMessage()
        return message if record.levelno == _PROGRESS else f"{record.levelname.lower()}: {message} (log: {self.path})"


def to_file(path, terminal=None) -> None:
    """Send stderr (line-buffered) and INFO-level logging to ``path``; warnings, progress and a failure's message
    also to ``terminal`` (default: the original stderr); end the process when the workflow's process ends."""
    terminal = sys.__stderr__ if terminal is None else terminal
    sys.stderr = open(path, "w", buffering=1)
    logging.basicConfig(stream=sys.stderr, level=logging.INFO, format=FORMAT, force=True)
    to_terminal = logging.StreamHandler(terminal)
    to_terminal.addFilter(_TerminalFilter())
    to_terminal.setFormatter(_TerminalFormatter(path))
    logging.getLogger().addHandler(to_terminal)

    def report_failure(kind, error, tb):
        traceback.print_exception(kind, error, tb, file=sys.stderr)
        message = f"{FAILED} {error_line(error)}"
        print(message, file=sys.stderr)
        print(f"{message} (traceback in {path})", file=terminal, flush=True)

    sys.excepthook = report_failure
    pid = os.environ.get(WORKFLOW_PID_VARIABLE)
    if pid and pid.isdigit() and int(pid) != os.getpid():
        watch_workflow(int(pid))


def error_line(error: BaseException) -> str:
    """The one-line message of ``error``: the library's own message for bad input, else type and message."""
    from .io import InputError

    text = " ".join(str(error).split())
    return text if isinstance(error, InputError) else f"{type(error).__name__}: {text}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def watch_workflow(pid: int, interval_s: float = WATCH_INTERVAL_S) -> threading.Thread:
    """Exit this process (status 1) within ``interval_s`` of process ``pid`` ending; returns the watching thread."""

    def watch():
        while _alive(pid):
            time.sleep(interval_s)
        logging.getLogger(__name__).error("the workflow's process %d has ended: stopping this stage", pid)
        logging.shutdown()
        os._exit(1)

    thread = threading.Thread(target=watch, name="watch-workflow", daemon=True)
    thread.start()
    return thread


class Progress:
    """Progress of a loop of ``total`` units: ``advance(n)`` after each part; a line 'label: done/total, elapsed,
    about T left' in the log, and on the terminal at most every :data:`PROGRESS_INTERVAL_S` and at the end."""

    def __init__(self, label: str, total: float, unit: str = "", logger: logging.Logger | None = None,
                 interval_s: float = PROGRESS_INTERVAL_S):
        self.label, self.total, self.unit = label, float(total), unit
        self.log = logger or logging.getLogger("sssfab.progress")
        self.interval_s = interval_s
        self.done = 0.0
        self.start = self._last = time.monotonic()

    def advance(self, n: float = 1, note: str = "") -> None:
        self.update(self.done + n, note)

    def finish(self) -> None:
        """All done (a loop that ends early)."""
        self.update(max(self.done, self.total))

    def update(self, done: float, note: str = "") -> None:
        """``done`` units are done; ``note`` (for example the current error) is added to the line."""
        self.done = float(done)
        now = time.monotonic()
        finished = self.done >= self.total
        if finished or now - self._last >= self.interval_s:
            self._last = now
            self.log.log(_PROGRESS, "%s", self.line(now, note))

    def line(self, now: float | None = None, note: str = "") -> str:
        elapsed = (time.monotonic() if now is None else now) - self.start
        unit = f" {self.unit}" if self.unit else ""
        text = f"{self.label}: {_count(self.done)}/{_count(self.total)}{unit}, {_duration(elapsed)}"
        if 0 < self.done < self.total:
            text += f", about {_duration(elapsed * (self.total - self.done) / self.done)} left"
        return f"{text}; {note}" if note else text


def _count(value: float) -> str:
    return f"{value:.0f}" if float(value).is_integer() else f"{value:.1f}"


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"
