"""Build and load the compiled Blahut-Arimoto loop and channel builder (``blahut_arimoto.cpp``)
with ctypes.

A plain C function (no torch, no Python API), built on first use with the system C++
compiler through the same cache as the SLDS-DVBF loops (``lssm_cli.models.native``:
``~/.cache/lssm/native/``, atomic rename, announced to ``on_build`` callbacks), keyed by
the source, the compiler and the flags. Where no compiler is found or the build fails,
``blahut_arimoto``, ``t_step_channels`` and ``candidate_empowerment`` keep their numpy code (the
reference; same results to rounding) with one warning. ``LSSM_NATIVE=0`` turns the compiled loop off.
"""

from __future__ import annotations

import ctypes
import os
import warnings
from pathlib import Path

import numpy as np

from lssm_cli.models import native

SOURCE = Path(__file__).with_name("blahut_arimoto.cpp")
BUILD_MESSAGE = "compiling the native Blahut-Arimoto loop (once, about 10 s)"
_loaded: dict[str, object] = {}

_F64 = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
_I64 = np.ctypeslib.ndpointer(np.int64, flags="C_CONTIGUOUS")


FLAGS = ["-O3", "-std=c++17", "-fPIC", "-shared", "-Wno-psabi"]


def _library_path() -> Path:
    key = native.library_key(SOURCE.read_bytes(), native.compiler_version(native.compiler()).encode(), " ".join(FLAGS).encode())
    return native.cache_dir() / f"lssm_ba_{key}.so"


def _compile(out: Path) -> None:
    native.run_compiler([native.compiler(), *FLAGS, str(SOURCE), "-o", str(out)], SOURCE.name)


def library():
    """The loaded library (``lssm_blahut_arimoto``, ``lssm_t_step_channels``,
    ``lssm_empowerment``), or None where it is turned off (``LSSM_NATIVE=0``) or could not be
    built (warned once per process)."""
    if "lib" in _loaded:
        return _loaded["lib"]
    lib = None
    if os.environ.get("LSSM_NATIVE", "1") != "0":
        try:
            lib = ctypes.CDLL(str(native.build_cached(_library_path(), _compile, BUILD_MESSAGE)))
            i64, f64 = ctypes.c_int64, ctypes.c_double
            model = [_F64, i64, i64, i64, _I64, i64, _I64, i64, _F64]  # pred, S, A, T, states, b, rows, J, new_rows
            for name, args in (("lssm_blahut_arimoto", [_F64, i64, i64, i64, f64, i64, _F64, _F64, _I64]),
                               ("lssm_t_step_channels", [*model, _F64]),
                               ("lssm_empowerment", [*model, f64, i64, _F64, _F64, _I64])):
                fn = getattr(lib, name)
                fn.restype, fn.argtypes = None, args
            lib.lssm_force_level.restype, lib.lssm_force_level.argtypes = ctypes.c_int, [ctypes.c_int]
            raw = lib["lssm_empowerment"]  # a second handle taking addresses: no per-call array checks
            vp = ctypes.c_void_p
            raw.restype, raw.argtypes = None, [vp, i64, i64, i64, vp, i64, vp, i64, vp, f64, i64, vp, vp, vp]
            _loaded["raw_empowerment"] = raw
        except (RuntimeError, OSError) as e:
            warnings.warn(f"lssm: native Blahut-Arimoto loop unavailable ({e}); exploration uses the numpy loop "
                          "(same results, slower). LSSM_NATIVE=0 silences this.", stacklevel=2)
            lib = None
    _loaded["lib"] = lib
    return lib


def raw_empowerment():
    """``lssm_empowerment`` taking array addresses (``a.ctypes.data``) instead of checked arrays,
    or None (see ``library``): for callers that have already made every array C-contiguous of
    the right dtype (``empowerment.candidate_empowerment``); about 25 us less a call."""
    return _loaded.get("raw_empowerment") if library() is not None else None


def kernel():
    """The C function ``lssm_blahut_arimoto``, or None (see ``library``)."""
    lib = library()
    return None if lib is None else lib.lssm_blahut_arimoto
