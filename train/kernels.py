"""Native CPU kernels for the backward pass of ReLU MLPs (``train/native/relu_backward.c``).

On CPU, the backward pass of a (rows x 256) layer spends as long on memory-bound elementwise
work as on its matmuls: the ReLU mask, the bias gradient (a column sum) and, for the critic's
one-output layer, an outer product and a matrix-vector product, each one full pass over the
activations. The C kernels do each layer's share in one pass. They are compiled on first use
with the system C compiler (``$CC``, else ``cc``; ``-O3 -march=native``) into
``$RELABEL_CACHE/kernels`` (default ``~/.cache/relabel/kernels``), keyed by the source, the
compiler, its flags and the CPU, and loaded with ctypes.

Off Linux, without a compiler, or with ``RELABEL_NATIVE_KERNELS=0``, :func:`available` is False
and callers use the torch equivalents; results are the same up to float summation order.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import Tensor

SOURCE = Path(__file__).with_name("native") / "relu_backward.c"
_DTYPES = {torch.float32: 0, torch.bfloat16: 1}
_P, _I64, _INT = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
_FLAGS = ["-O3", "-march=native", "-shared", "-fPIC"]
if platform.machine().lower() in ("x86_64", "amd64"):
    _FLAGS.insert(2, "-mprefer-vector-width=512")  # AVX-512 CPUs: gcc would pick 256-bit vectors
XTG_MAX_INPUTS = 64  # above this, x.T @ m is better left to a matmul


def cache_dir() -> Path:
    """Where compiled kernels live: ``$RELABEL_CACHE/kernels`` or ``~/.cache/relabel/kernels``."""
    root = os.environ.get("RELABEL_CACHE")
    return (Path(root).expanduser() if root else Path.home() / ".cache" / "relabel") / "kernels"


def _cpu_signature() -> str:
    """The CPU model and feature flags (``-march=native`` code runs only where they match)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or platform.machine()
    keep = [line for line in lines if line.startswith(("model name", "flags", "Features", "CPU part"))]
    return "\n".join(dict.fromkeys(keep))


def _compile(compiler: str, source: bytes, target: Path) -> None:
    """Compile ``source`` into the shared library ``target``, atomically (no half-written file):
    with OpenMP where the compiler has it (the kernels then share torch's thread pool), else
    with plain POSIX threads."""
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        src, lib = Path(tmp) / "kernels.c", Path(tmp) / target.name
        src.write_bytes(source)
        base = [compiler, *_FLAGS, "-o", str(lib), str(src)]
        try:
            subprocess.run([*base, "-fopenmp", "-lpthread", "-lm"], check=True, capture_output=True, timeout=120)
        except subprocess.CalledProcessError:
            subprocess.run([*base, "-lpthread", "-lm"], check=True, capture_output=True, timeout=120)
        os.replace(lib, target)


@functools.cache
def library() -> ctypes.CDLL | None:
    """The compiled kernels, building them if needed; None when disabled or not buildable."""
    if os.environ.get("RELABEL_NATIVE_KERNELS", "1") == "0" or platform.system() != "Linux":
        return None
    compiler = shutil.which(os.environ.get("CC", "cc"))
    if compiler is None:
        return None
    source = SOURCE.read_bytes()
    parts = [source, compiler.encode(), " ".join(_FLAGS).encode(), _cpu_signature().encode()]
    key = hashlib.sha256(b"\0".join(parts)).hexdigest()[:16]
    target = cache_dir() / f"relu_backward-{key}.so"
    try:
        if not target.exists():
            _compile(compiler, source, target)
        lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError) as err:
        detail = getattr(err, "stderr", b"") or b""
        warnings.warn(
            f"native training kernels unavailable ({compiler}: {err} {detail.decode(errors='replace')[:200]}); "
            "using torch ops",
            RuntimeWarning,
            stacklevel=2,
        )
        return None
    lib.relu_backward_colsum.argtypes = [_INT, _P, _P, _P, _P, _I64, _I64, _I64, _INT]
    lib.outer_relu_backward.argtypes = [_INT, _P, _P, _P, _P, _P, _P, _I64, _I64, _I64, _INT]
    lib.relu_backward_xtg.argtypes = [_INT, _P, _P, _P, _P, _P, _I64, _I64, _I64, _I64, _INT]
    lib.relu_backward_colsum.restype = lib.outer_relu_backward.restype = lib.relu_backward_xtg.restype = _INT
    return lib


_enabled = True


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within the block, :func:`available` is False (callers use torch ops), e.g. to compare."""
    global _enabled
    previous, _enabled = _enabled, False
    try:
        yield
    finally:
        _enabled = previous


def available() -> bool:
    """Whether the native kernels are built, loaded and not :func:`disabled`."""
    return _enabled and library() is not None


def supports(*tensors: Tensor) -> bool:
    """Whether the kernels can take these tensors: CPU, contiguous, one dtype (float32 or bfloat16)."""
    dtype = tensors[0].dtype
    return (
        dtype in _DTYPES
        and all(t.device.type == "cpu" and t.is_contiguous() and t.dtype == dtype for t in tensors)
        and available()
    )


def _threads() -> int:
    return max(1, torch.get_num_threads())


def _layout(y: Tensor) -> tuple[int, int, int]:
    """(groups, rows per group, width) of an (n, h) or stacked (G, N, h) activation."""
    if y.dim() == 2:
        return 1, y.shape[0], y.shape[1]
    groups, rows, width = y.shape
    return groups, rows, width


def _squeeze(t: Tensor, stacked: bool) -> Tensor:
    return t if stacked else t[0]


def relu_backward_colsum(grad: Tensor, y: Tensor, out: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``grad`` masked by ``y > 0`` (y: the ReLU's output), and its column sums (float32).

    ``grad`` and ``y`` are (n, h), or (G, N, h) for a stack of G networks (sums per network:
    (G, h)); contiguous, same dtype. ``out`` may be ``grad`` (in place).
    """
    groups, rows, h = _layout(y)
    out = torch.empty_like(grad) if out is None else out
    partial = torch.zeros(_threads(), groups, h, dtype=torch.float32)
    lib = library()
    assert lib is not None and supports(grad, y, out) and grad.shape == y.shape == out.shape
    used = lib.relu_backward_colsum(
        _DTYPES[y.dtype], grad.data_ptr(), y.data_ptr(), out.data_ptr(), partial.data_ptr(),
        groups * rows, h, rows, partial.shape[0],
    )  # fmt: skip
    return out, _squeeze(partial[:used].sum(0), y.dim() == 3)


def relu_backward_xtg(grad: Tensor, y: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
    """For a first layer ``y = relu(x @ w + b)`` with few inputs (x (n, k), k <= ``XTG_MAX_INPUTS``):

    with ``m`` = ``grad`` masked by ``y > 0`` (grad, y (n, h)), returns the column sums of m
    (the bias gradient, float32) and ``x.T @ m`` (k, h) (the weight gradient, float32), in one
    pass that never stores m. For when nobody needs the gradient of x itself. Stacked inputs
    (G, N, ...) give (G, h) and (G, k, h).
    """
    groups, rows, h = _layout(y)
    k = x.shape[-1]
    partial_sums = torch.zeros(_threads(), groups, h, dtype=torch.float32)
    partial_xtg = torch.zeros(_threads(), groups, k, h, dtype=torch.float32)
    lib = library()
    assert lib is not None and supports(grad, y, x) and grad.shape == y.shape and x.shape[:-1] == y.shape[:-1]
    assert 0 < k <= XTG_MAX_INPUTS
    used = lib.relu_backward_xtg(
        _DTYPES[y.dtype], grad.data_ptr(), y.data_ptr(), x.data_ptr(), partial_sums.data_ptr(),
        partial_xtg.data_ptr(), groups * rows, h, k, rows, partial_sums.shape[0],
    )  # fmt: skip
    stacked = y.dim() == 3
    return _squeeze(partial_sums[:used].sum(0), stacked), _squeeze(partial_xtg[:used].sum(0), stacked)


def outer_relu_backward(grad: Tensor, w: Tensor, y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """For a one-output layer ``q = y @ w + b`` after a ReLU (y (n, h), w (h,), grad (n,)):

    returns the gradient at the ReLU's input, ``outer(grad, w)`` masked by ``y > 0`` (n, h),
    its column sums (the ReLU layer's bias gradient, float32), and ``y.T @ grad`` (the
    weight gradient, float32). Stacked: y (G, N, h), w (G, h), grad (G, N); sums (G, h).
    """
    groups, rows, h = _layout(y)
    out = torch.empty_like(y)
    partial = torch.zeros(2, _threads(), groups, h, dtype=torch.float32)
    lib = library()
    assert lib is not None and supports(grad, w, y) and grad.shape == y.shape[:-1] and w.shape == (*y.shape[:-2], h)
    w32 = w.float().contiguous()  # groups x h values: the kernel reads the weights in float32
    used = lib.outer_relu_backward(
        _DTYPES[y.dtype], grad.data_ptr(), w32.data_ptr(), y.data_ptr(), out.data_ptr(),
        partial[0].data_ptr(), partial[1].data_ptr(), groups * rows, h, rows, partial.shape[1],
    )  # fmt: skip
    sums = partial[:, :used].sum(1)
    stacked = y.dim() == 3
    return out, _squeeze(sums[0], stacked), _squeeze(sums[1], stacked)
