"""The daemon's first start on a machine: is the compiled path ready, and compiling it
in the background while the interim path serves.

numba compiles the solver, tracker and driver kernels the first time they run (about
80 s of CPU on the 2-core reference machine, minutes on a small board) and keeps the
machine code in its on-disk cache. A daemon that waited for that would publish nothing
for a minute or more. Instead (``docs/daemon.md``, "First start"):

* :func:`compiled_ready` tells from a stamp file whether the compiled path was warmed up
  in full (every kernel family, :func:`compile_set`) with the present kernel sources,
  numba, Python and CPU (numba's cache is keyed on the same);
* if not, the daemon serves with the interim path (:class:`drivers.interpreted.
  InterpretedDriver`, ``Pipeline(interim=True)``: numpy and scipy, nothing compiled),
  while :class:`BackgroundCompile` runs this module (``python -m gateway.first_start
  CONFIG.pickle``) in a child process at a lower priority: it does the daemon's warm-up
  for the configuration (and for the default solver and tracker when the configuration
  leaves either out), which compiles into the shared cache, writes the stamp and exits;
* the daemon then loads the compiled path from that cache (about 1.5 s, in a thread)
  and swaps it in between two rounds.

A stamp without a cache (the cache deleted by hand) only costs the old behaviour: the
warm-up compiles at start. A cache without a stamp (first start after an upgrade) costs a
short interim phase: the child finds everything in the cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import pickle
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from gateway.child import ChildProcess
from gateway.config import GatewayConfig, SolverConfig, TrackerConfig
from solver.registry import DEFAULT_SOLVER

if TYPE_CHECKING:
    from gateway.pipeline import Pipeline

_log = logging.getLogger(__name__)

#: Niceness added to the compile child: the interim path keeps the CPU it needs.
COMPILE_NICENESS = 10


def _cache_dir() -> Path:
    """Where numba keeps the driver kernels' cache (``NUMBA_CACHE_DIR`` or next to the
    sources), which is where the stamp goes: deleting the cache deletes the stamp."""
    from drivers.kernels.decoder import feed

    path = getattr(getattr(feed, "_cache", None), "_cache_path", None)
    if path is None:  # a numba without the attribute: its configured directory
        path = os.environ.get("NUMBA_CACHE_DIR") or tempfile.gettempdir()
    return Path(path)


def stamp_key() -> dict[str, object]:
    """What the compiled path depends on: the kernels' sources, numba, Python and the CPU
    numba compiles for (the configuration does not enter: see :func:`compile_set`)."""
    import llvmlite.binding as llvm
    import numba

    from drivers.kernels import jit as driver_jit
    from solver.kernels import jit as solver_jit

    return {
        "numba": numba.__version__,
        "python": sys.version.split()[0],
        "cpu": llvm.get_host_cpu_name(),
        "kernels": [list(x) for x in solver_jit.SOURCE_STAMP + driver_jit.SOURCE_STAMP],
    }


def stamp_path() -> Path:
    """The stamp file of the compiled path (see the module docstring)."""
    key = json.dumps(stamp_key(), sort_keys=True).encode()
    return _cache_dir() / f"uwb-gateway-compiled-{hashlib.sha256(key).hexdigest()[:16]}.json"


def compiled_ready() -> bool:
    """True when the compiled path was warmed up in full on this machine with the present
    code (its stamp exists): loading it from the cache then takes about a second."""
    try:
        return stamp_path().is_file()
    except OSError:
        return False


def mark_compiled(seconds: float) -> None:
    """Write the stamp after a full warm-up (:func:`compile_set`) that took ``seconds``;
    a cache directory that cannot be written only costs the next start an interim phase
    (logged)."""
    path = stamp_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"key": stamp_key(), "warm_up_s": round(seconds, 2),
                                   "unix_s": round(time.time(), 3)}), "utf-8")
        tmp.replace(path)
    except OSError as exc:
        _log.warning("cannot write the compiled-path stamp %s: %s", path, exc)


def is_full_set(cfg: GatewayConfig) -> bool:
    """Whether warming ``cfg`` up compiles every kernel family: the production solver
    and the tracker (the predictor, the other solvers and the model fit need none)."""
    return cfg.solver.name == DEFAULT_SOLVER and cfg.tracker.enabled


def compile_set(cfg: GatewayConfig) -> list[GatewayConfig]:
    """The configurations a full warm-up for ``cfg`` runs: ``cfg`` itself, plus the
    default solver and tracker on its body when ``cfg`` leaves either out, so the stamp
    means the same whichever configuration wrote it."""
    if is_full_set(cfg):
        return [cfg]
    return [cfg, replace(cfg, solver=SolverConfig(), tracker=TrackerConfig())]


def warm_up(pipeline: Pipeline) -> float:
    """Compile (or load from the cache) everything the daemon's compiled path runs: the
    pipeline's solver, predictor and tracker, and the driver. Returns seconds."""
    from drivers.compiled import warm_up as warm_up_driver

    return pipeline.warm_up() + warm_up_driver()


class BackgroundCompile:
    """This module run as a child process that compiles ``cfg``'s compiled path into the
    shared cache (see the module docstring).

    Raises:
        OSError: the child cannot be started (or its configuration file written).
    """

    def __init__(self, cfg: GatewayConfig) -> None:
        fd, name = tempfile.mkstemp(prefix="uwb-gateway-config-", suffix=".pickle")
        with os.fdopen(fd, "wb") as f:
            pickle.dump(cfg, f)
        self._config_file = Path(name)
        self.started = time.monotonic()
        #: seconds the child took, once it has exited
        self.seconds: float | None = None
        self.child = ChildProcess([sys.executable, "-m", "gateway.first_start", name],
                                  dict(os.environ), "compile")

    def poll(self) -> str:
        """``"running"``, ``"done"`` (exit 0: the stamp is written) or ``"failed"``."""
        rc = self.child.p.poll()
        if rc is None:
            return "running"
        if self.seconds is None:
            self.seconds = time.monotonic() - self.started
            self._config_file.unlink(missing_ok=True)
        return "done" if rc == 0 else "failed"

    def error(self) -> str:
        """The child's last output lines (why it failed)."""
        return self.child.tail(8)

    def stop(self) -> None:
        """End the child (a stop of the daemon); its cache writes are atomic."""
        self.child.stop(5.0)
        self._config_file.unlink(missing_ok=True)


def main(argv: list[str] | None = None) -> int:
    """``python -m gateway.first_start [--if-needed] [CONFIG.pickle]``: compile the
    compiled path into numba's cache (``NUMBA_CACHE_DIR``) and stamp it. The daemon's
    child passes its configuration; without one, the default configuration (compiling
    ahead of time, e.g. after an install); ``--if-needed``: nothing to do when the stamp
    exists. Exit 0 once done; 1 (traceback on stderr) otherwise."""
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["--if-needed"]:
        if compiled_ready():
            print(f"compiled path ready ({stamp_path()})", flush=True)
            return 0
        args = args[1:]
    if len(args) > 1:
        print("usage: python -m gateway.first_start [--if-needed] [CONFIG.pickle]",
              file=sys.stderr)
        return 2
    if args:
        with contextlib.suppress(OSError):  # not allowed: compile at the same priority
            os.nice(COMPILE_NICENESS)
        with open(args[0], "rb") as f:
            cfg = pickle.load(f)
        if not isinstance(cfg, GatewayConfig):
            print(f"{args[0]}: not a gateway configuration", file=sys.stderr)
            return 2
    else:
        from gateway.config import default_config

        cfg = default_config()
    from gateway.pipeline import Pipeline

    t0 = time.process_time()
    seconds = sum(warm_up(Pipeline(c)) for c in compile_set(cfg))
    mark_compiled(seconds)
    print(f"compiled path ready in {seconds:.1f} s ({time.process_time() - t0:.1f} s CPU)",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
