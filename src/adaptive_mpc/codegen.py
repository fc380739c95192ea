"""CasADi functions compiled to C where a compiler is present, interpreted where not.

``FastFunction(f)`` evaluates ``f`` in place on preallocated numpy arrays (``Function.buffer``:
no DM conversion per call, which costs more than evaluating these small functions). Where a C
compiler is present it also generates ``f``'s C code and compiles it into a shared library in
the cache (``$ADAPTIVE_MPC_CACHE``, default ``~/.cache/adaptive-mpc``; the file is named by a
hash of the code, so a changed model compiles anew). The compiler runs in a background thread:
until the library is ready, CasADi's virtual machine evaluates the same expression graph, whose
results are bit-identical (the compiled code performs the same IEEE operations in the same order,
without contraction), so a switch in the middle of a run changes nothing but its speed.
``ADAPTIVE_MPC_CODEGEN=0`` keeps every function interpreted; ``status`` says which is in use.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None

import casadi as ca
import numpy as np

# -O1: measured as fast as -O2 on these functions (within noise) at two thirds of the compile time;
# no -ffast-math and no -march: the compiled results must equal the interpreted ones bit for bit
CFLAGS = ("-O1", "-fPIC", "-shared", "-ffp-contract=off")
COMPILE_TIMEOUT_S = 600
POLL_S = 0.5  # how often a process waits on another's compilation checks for its library


def cache_dir() -> Path:
    return Path(os.environ.get("ADAPTIVE_MPC_CACHE") or Path.home() / ".cache" / "adaptive-mpc") / "codegen"


def compiler() -> str | None:
    """The C compiler to use: $CC, else cc, gcc or clang on the PATH; None without one."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def codegen_enabled() -> bool:
    return os.environ.get("ADAPTIVE_MPC_CODEGEN", "1").strip().lower() not in ("0", "false", "no", "off")


class _Buffer:
    def __init__(self, f: ca.Function, args: list[np.ndarray], res: list[np.ndarray]):
        self.buf, self.eval = f.buffer()
        for i, a in enumerate(args):
            self.buf.set_arg(i, memoryview(a))
        for i, r in enumerate(res):
            self.buf.set_res(i, memoryview(r))


class FastFunction:
    """``f`` evaluated on preallocated arrays, compiled once the compiler is done (see the module).

    ``args[i]`` / ``res[i]`` hold the nonzeros of input / output i; ``res`` is overwritten by the
    next call, so a caller that keeps a result copies it.
    """

    def __init__(self, f: ca.Function, compile: bool = True):
        self.function = f
        self.args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._buffer = _Buffer(f, self.args, self.res)
        self._lib: Path | None = None  # the library being waited for
        self._compiler: subprocess.Popen | None = None
        self._next_poll = 0.0
        self.status = "interpreted"
        if not compile:
            return
        if not codegen_enabled():
            self.status = "interpreted (ADAPTIVE_MPC_CODEGEN=0)"
            return
        cc = compiler()
        if fcntl is None:
            self.status = "interpreted (no file locks on this platform)"
            return
        if cc is None:
            self.status = "interpreted (no C compiler found)"
            return
        self._start(cc)

    # -- compilation ----------------------------------------------------------------------------
    def _start(self, cc: str) -> None:
        tmp = Path(tempfile.mkdtemp(prefix="adaptive-mpc-codegen-"))
        gen = ca.CodeGenerator(f"{self.function.name()}.c", {"with_header": False})
        gen.add(self.function)
        source = Path(gen.generate(f"{tmp}{os.sep}"))  # into tmp, without touching the working directory
        key = source.read_bytes() + " ".join((cc, *CFLAGS)).encode()
        self._lib = cache_dir() / f"{self.function.name()}-{hashlib.sha256(key).hexdigest()[:16]}.so"
        if self._lib.exists() or _failure(self._lib) is not None or _compiling(self._lib):
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            # a detached process compiles, so the library is finished even if this one exits first
            self._compiler = subprocess.Popen(
                [sys.executable, "-m", "adaptive_mpc.codegen", cc, str(source), str(self._lib)],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True)
        self.status = "interpreted (compiling in the background)"
        self._next_poll = 0.0
        self._poll()

    def _poll(self) -> None:
        """Switch to the compiled library once it is there."""
        now = time.monotonic()
        if now < self._next_poll:
            return
        self._next_poll = now + POLL_S
        if self._lib.exists():
            self._load()
            return
        failure = _failure(self._lib)
        own_running = self._compiler is not None and self._compiler.poll() is None
        if failure is None and (own_running or _compiling(self._lib)):
            return
        if self._compiler is not None and not own_running and failure is None and not self._lib.exists():
            failure = f"the compiler process ended with code {self._compiler.returncode} and no library"
        if failure is not None or self._compiler is None:
            self.status = f"interpreted (compiling failed: {failure or 'no library after the other process'})"
            self._lib = None

    def _load(self) -> None:
        ext = ca.external(self.function.name(), str(self._lib))
        self._buffer = _Buffer(ext, self.args, self.res)
        self.status = f"compiled ({self._lib})"
        self._lib = None

    def wait(self, timeout_s: float = COMPILE_TIMEOUT_S) -> str:
        """Block until the compilation (this process's or another's) has ended; the status."""
        end = time.monotonic() + timeout_s
        while self._lib is not None and time.monotonic() < end:
            self._next_poll = 0.0
            self._poll()
            if self._lib is not None:
                time.sleep(0.05)
        return self.status

    # -- evaluation -----------------------------------------------------------------------------
    def __call__(self, *args) -> list[np.ndarray]:
        if self._lib is not None:
            self._poll()
        for a, x in zip(self.args, args):
            a[:] = x
        self._buffer.eval()
        if self._buffer.buf.ret() != 0:
            raise RuntimeError(f"evaluating {self.function.name()} failed (return code {self._buffer.buf.ret()})")
        return self.res

    def stats(self) -> dict:
        """The statistics of the last call (a solver's success and return status)."""
        return self._buffer.buf.stats()


def _failure(lib: Path) -> str | None:
    """The compiler's first error line, where compiling this library failed before."""
    err = lib.with_suffix(".err")
    return err.read_text(errors="replace").strip()[:160] or "unknown error" if err.exists() else None


def _compiling(lib: Path) -> bool:
    """Whether a live process holds the library's lock (a process's locks end with it)."""
    lock = lib.with_suffix(".lock")
    if not lock.exists():
        return False
    with open(lock, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
    return False


def compile_library(cc: str, source: Path, lib: Path) -> int:
    """Compile ``source`` into ``lib`` under the library's lock; a failure leaves ``lib``.err."""
    lib.parent.mkdir(parents=True, exist_ok=True)
    with open(lib.with_suffix(".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a concurrent compilation of the same library finishes first
        try:
            if lib.exists():
                return 0
            partial = lib.parent / f".{lib.name}.{os.getpid()}.tmp"
            done = subprocess.run([cc, *CFLAGS, str(source), "-o", str(partial), "-lm"], capture_output=True,
                                  timeout=COMPILE_TIMEOUT_S)
            if done.returncode != 0:
                lines = done.stderr.decode(errors="replace").strip().splitlines()
                lib.with_suffix(".err").write_text(lines[0] if lines else f"exit code {done.returncode}")
                partial.unlink(missing_ok=True)
                return 1
            os.replace(partial, lib)  # atomic: readers see the whole library or none
            return 0
        finally:
            shutil.rmtree(source.parent, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(compile_library(sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])))
