"""Build and load the compiled Blahut-Arimoto loop (``blahut_arimoto.cpp``) with ctypes.

A plain C function (no torch, no Python API), built on first use with the system C++
compiler through the same cache as the SLDS-DVBF loops (``lssm_cli.models.native``:
``~/.cache/lssm/native/``, atomic rename, announced to ``on_build`` callbacks), keyed by
the source, the compiler and the flags. Where no compiler is found or the build fails,
``blahut_arimoto`` keeps its numpy loop (the reference; same results to rounding) with one
warning. ``LSSM_NATIVE=0`` turns the compiled loop off.
"""

from __future__ import annotations

import ctypes
import os
import platform
import warnings
from pathlib import Path

import numpy as np

from lssm_cli.models import native

SOURCE = Path(__file__).with_name("blahut_arimoto.cpp")
BUILD_MESSAGE = "compiling the native Blahut-Arimoto loop (once, about 3 s)"
_loaded: dict[str, object] = {}

_F64 = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
_I64 = np.ctypeslib.ndpointer(np.int64, flags="C_CONTIGUOUS")


FLAGS = ["-O3", "-std=c++17", "-fPIC", "-shared", "-fopenmp-simd", "-Wno-psabi"]


def _libs() -> list[str]:
    """glibc's vector maths (libmvec) where the source uses it (x86-64 Linux)."""
    return ["-lmvec"] if platform.machine() == "x86_64" and platform.system() == "Linux" else []


def _library_path() -> Path:
    key = native.library_key(SOURCE.read_bytes(), native.compiler_version(native.compiler()).encode(), " ".join(FLAGS + _libs()).encode())
    return native.cache_dir() / f"lssm_ba_{key}.so"


def _compile(out: Path) -> None:
    native.run_compiler([native.compiler(), *FLAGS, str(SOURCE), "-o", str(out), *_libs()], SOURCE.name)


def kernel():
    """The C function ``lssm_blahut_arimoto``, or None where it is turned off
    (``LSSM_NATIVE=0``) or could not be built (warned once per process)."""
    if "kernel" in _loaded:
        return _loaded["kernel"]
    fn = None
    if os.environ.get("LSSM_NATIVE", "1") != "0":
        try:
            fn = ctypes.CDLL(str(native.build_cached(_library_path(), _compile, BUILD_MESSAGE))).lssm_blahut_arimoto
            fn.restype = None
            fn.argtypes = [_F64, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, ctypes.c_double, ctypes.c_int64,
                           _F64, _F64, _I64]
        except (RuntimeError, OSError) as e:
            warnings.warn(f"lssm: native Blahut-Arimoto loop unavailable ({e}); exploration uses the numpy loop "
                          "(same results, slower). LSSM_NATIVE=0 silences this.", stacklevel=2)
            fn = None
    _loaded["kernel"] = fn
    return fn
