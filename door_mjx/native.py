"""Build and load the native physics step (door_mjx/native/step_ffi.cc), an XLA FFI custom call.

The library is compiled on first use with the system's C++ compiler against the headers that the installed
jaxlib (XLA's FFI API) and mujoco wheels ship, and linked to that mujoco's own libmujoco, so it always
matches the installed versions. It is cached under ``$DOOR_MJX_CACHE`` (default ``~/.cache/door_mjx``),
named by a hash of the source, both versions and the compiler, so a later process loads it at once.
Nothing is built at import time. Where no compiler is found or the build fails, :func:`load` raises
:class:`NativeBuildError` naming the command and its output; the callback path needs none of this.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
from pathlib import Path

SOURCE = Path(__file__).with_name("native") / "step_ffi.cc"
TARGET = "door_mjx_step"  # the FFI target's name in XLA's registry

# ctypes type of the world sync that the C side calls back (int (const float*, int64, int64, int64*)).
SYNC_FN = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_float), ctypes.c_int64, ctypes.c_int64,
                           ctypes.POINTER(ctypes.c_int64))


class NativeBuildError(RuntimeError):
    """The native step could not be built or loaded; the message says why and what was run."""


@functools.cache  # the installed packages' paths and versions: asked three times on a first load
def _paths():
    import jax
    import jaxlib
    import mujoco

    mj_dir = Path(mujoco.__file__).parent
    libs = sorted(mj_dir.glob("libmujoco.so*")) or sorted(mj_dir.glob("libmujoco*.dylib"))
    if not libs:
        raise NativeBuildError(f"no libmujoco shared library beside {mujoco.__file__}")
    return Path(jax.ffi.include_dir()), mj_dir / "include", libs[0], jaxlib.__version__, mujoco.__version__


def compiler() -> str | None:
    """The C++ compiler the build uses: ``$CXX``, else c++, g++ or clang++ on the PATH (None: none)."""
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def build_command(out: Path) -> list[str]:
    cxx = compiler()
    if cxx is None:
        raise NativeBuildError("no C++ compiler found ($CXX, c++, g++, clang++): the native physics step needs "
                               "one; use the callback path (DoorEnv(config, native=False)) without it")
    ffi_inc, mj_inc, lib, _, _ = _paths()
    return [cxx, "-O2", "-std=c++17", "-shared", "-fPIC", "-I", str(ffi_inc), "-I",
            str(mj_inc), str(SOURCE), "-o", str(out), str(lib), f"-Wl,-rpath,{lib.parent}", "-lpthread"]


def library_path() -> Path:
    """Where the library for the installed versions lives (built there if missing)."""
    _, _, lib, jax_v, mj_v = _paths()
    flags = " ".join(build_command(Path("out")))  # the compiler and its flags
    digest = hashlib.sha256(SOURCE.read_bytes() + f"{jax_v} {mj_v} {flags}".encode()).hexdigest()[:16]
    cache = Path(os.environ.get("DOOR_MJX_CACHE", Path.home() / ".cache" / "door_mjx"))
    return cache / f"step_ffi-{digest}.so"


@functools.cache  # one library and one registration per process (XLA's registry is process-wide)
def load() -> ctypes.CDLL:
    """The loaded library, its FFI target registered with XLA for the CPU."""
    import jax

    path = library_path()
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")  # another process may build the same one
        cmd = build_command(tmp)
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise NativeBuildError(f"building the native physics step failed: {exc}\n  {' '.join(cmd)}") from exc
        if done.returncode != 0:
            tmp.unlink(missing_ok=True)
            raise NativeBuildError(f"building the native physics step failed (exit {done.returncode}):\n  "
                                   f"{' '.join(cmd)}\n{done.stderr[-4000:]}")
        os.replace(tmp, path)
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        raise NativeBuildError(f"loading {path} failed: {exc}") from exc
    lib.door_physics_new.restype = ctypes.c_void_p
    lib.door_physics_new.argtypes = [ctypes.c_int64, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                                     ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_int), ctypes.c_int,
                                     SYNC_FN]
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.DoorMjxStep), platform="cpu")
    return lib
