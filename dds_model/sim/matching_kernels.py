"""The fused soft block matcher: the reference's ZNCC and local soft-argmax in one C++ pass per tile, and its backward.

``soft_block_match`` (matching_torch.py) builds each row band's whole (B, K, rows, W) cost volume in torch: tens of
millions of entries written and re-read by a dozen ops (with gradients, rebuilt in backward).
``fast_soft_block_match`` gives the same result (the costs bit for bit; the soft-argmax to rounding) from
``csrc/soft_match.cpp``, which per tile of TILE_H x TILE_W pixels computes every candidate's costs into a buffer that
stays in cache, then both softmaxes over it, on all cores. With gradients, ``_FusedSoftMatch`` runs that forward and
``csrc/soft_match_backward.cpp``, which recomputes each tile's costs and returns the gradients of the image, the
references, their block statistics and beta: the reference's gradients to rounding, with nothing of the volume stored.

The kernels are compiled with g++ at first use (about 15 s on 2 cores) into torch's extension cache
(``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``), keyed by the sources, the flags, the compiler and
the CPU (the build is ``-march=native``), and loaded with ctypes: no torch headers and no ninja (``load_inline``
needs both). They run on torch's OpenMP pool (built with ``-fopenmp``, their ``libgomp`` resolving to the copy torch
has loaded: one OpenMP runtime in the process; a compiler without OpenMP builds them on std::threads). A cached
library is loaded only if its size and sha256 match the marker its build wrote beside it (``.so.sha256``); otherwise
it is rebuilt (a damaged library would crash the process in dlopen rather than raise).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch
from torch.utils.cpp_extension import get_default_build_root

from dds_model.base.conventions import FALLOFF_LENGTH_UNIT_M
from dds_model.base.errors import DDSError, ShapeError
from dds_model.config import MatchingConfig
from dds_model.sim import kernel_abi
from dds_model.sim.matching_torch import (
    LOCATE_BETA,
    MatchResult,
    candidates,
    check_match_inputs,
    check_span,
    finish_match,
    prepare_match,
    prepare_refs,
    standardise_image,
)

CSRC = Path(__file__).with_name("csrc")
# Compiled into one library: the matcher's forward and backward, and the later passes' window means and slanted
# costs (sim/recentre.py, sim/slanted_rematch.py).
SOURCES = (CSRC / "soft_match.cpp", CSRC / "soft_match_backward.cpp", CSRC / "passes.cpp")
HEADERS = (CSRC / "soft_match.h",)
# -ffp-contract=off: a fused multiply-add would round the costs differently from torch's separate ops, and which
# products the compiler fuses follows -march. Without it the answers do not depend on the build: the x86-64 baseline
# (SSE2), x86-64-v3 and -march=native (znver3, AVX2) builds gave bit-identical results in every kernel on a 2-core
# AMD EPYC (with vectors of GROUP = 16 lanes on every build then, where the AVX2 build's matcher ran x1.5 faster
# than the SSE2 one, interleaved in one process). GROUP is now 16 on AVX-512 builds and 8 elsewhere (soft_match.h):
# the AVX2 matcher x2.1 faster again, the answers the same.
# -fno-math-errno, -fno-trapping-math: let sqrt vectorise (no value changes: errno and FP flags only).
# -fopenmp: the kernels run on the OpenMP pool (soft_match.h, on_threads); the library's libgomp.so.1 resolves to
# the copy torch has loaded (load_kernel runs after torch's import), so they share torch's threads.
CXX_FLAGS = (
    "-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math",
    "-std=c++17", "-shared", "-fPIC", "-pthread", "-fopenmp",
)  # fmt: skip
KERNEL_ERRORS = {1: "bad block, shift count or window", 2: "a window would read past the references"}
SLANT_ERRORS = {1: "bad block, n_sub or candidate count", 2: "a pixel within block / 2 of the image's edge"}


class FastMatcherUnavailable(DDSError):
    """The fused kernel could not be built or loaded (no C++ compiler, or it failed)."""


def _compiler() -> str:
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if not cxx:
        raise FastMatcherUnavailable("fast matcher: no C++ compiler (set CXX or install g++)")
    return cxx


def _cpu_id() -> str:
    """The CPU's flags (a -march=native build only runs where they hold)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return os.uname().machine


def _library_path(cxx: str) -> Path:
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    texts = [f.read_text() for f in (*SOURCES, *HEADERS)]
    key = hashlib.sha256("\n".join([*texts, *CXX_FLAGS, version, _cpu_id()]).encode()).hexdigest()[:16]
    root = os.environ.get("TORCH_EXTENSIONS_DIR") or get_default_build_root()
    return Path(root) / "dds_soft_match" / f"soft_match_{key}.so"


def marker_path(lib: Path) -> Path:
    """The file beside a built library that holds its size and sha256 (written after the library is complete)."""
    return lib.with_name(lib.name + ".sha256")


def _digest(lib: Path) -> str:
    return f"{lib.stat().st_size} {hashlib.sha256(lib.read_bytes()).hexdigest()}"


def library_intact(lib: Path) -> bool:
    """True when ``lib`` is the file its build left: same size and sha256 as its marker. A cached library that was
    cut short or overwritten (a full disk, another tool) would crash the process in dlopen (SIGBUS) instead of
    raising, so it is rebuilt rather than loaded."""
    try:
        return lib.is_file() and marker_path(lib).read_text().strip() == _digest(lib)
    except OSError:
        return False


def _build(cxx: str, lib: Path) -> None:
    """Compile the kernels into ``lib`` and write its marker. Raises FastMatcherUnavailable if the build fails."""
    lib.parent.mkdir(parents=True, exist_ok=True)
    # Build under a temporary name and rename: concurrent first uses (test workers) never load a partial file. Not
    # base.atomic.atomic_write: the linker replaces its output file (unlink and create), so a lock held on the
    # temporary would not cover the file it writes, and atomic_write's chmod to the umask's 0o666 would drop the
    # library's executable bits.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)
    os.close(fd)
    r = subprocess.run([cxx, *CXX_FLAGS, *map(str, SOURCES), "-o", tmp], capture_output=True, text=True)
    if r.returncode != 0:  # a compiler without OpenMP: the kernels spawn their own threads (soft_match.h, on_threads)
        flags = [f for f in CXX_FLAGS if f != "-fopenmp"]
        r = subprocess.run([cxx, *flags, *map(str, SOURCES), "-o", tmp], capture_output=True, text=True)
    if r.returncode != 0:
        Path(tmp).unlink(missing_ok=True)
        tail = (r.stderr.strip().splitlines() or ["no output"])[-1]
        raise FastMatcherUnavailable(f"fast matcher: {cxx} failed to build {SOURCES[0].name}: {tail}")
    digest = _digest(Path(tmp))
    fd, tmp_marker = tempfile.mkstemp(suffix=".sha256", dir=lib.parent)
    with os.fdopen(fd, "w") as fh:
        fh.write(digest + "\n")
    os.replace(tmp, lib)
    os.replace(tmp_marker, marker_path(lib))


@functools.cache
def load_kernel() -> ctypes.CDLL:
    """The compiled kernel, built on first use and cached on disk.

    Raises:
        FastMatcherUnavailable: if there is no compiler or the build fails.
    """
    cxx = _compiler()
    lib = _library_path(cxx)
    if not library_intact(lib):
        _build(cxx, lib)
    so = ctypes.CDLL(str(lib))
    kernel_abi.declare(so)
    return so


def _entry(family: str, dtype: torch.dtype) -> kernel_abi.Entry:
    """The C entry of ``family`` (``kernel_abi.SIGNATURES``) for ``dtype``, called by its parameters' names."""
    return kernel_abi.entry(load_kernel(), family, dtype)


_BUILD_FAILURES: list[str] = []
# The last few references prepared (standardised, padded, block statistics): a pipeline passes the same cached
# references every frame. Keyed by identity and version; the entry holds the tensor, so its id is not reused.
_REFS_CACHE: dict[tuple, tuple] = {}
REFS_CACHE_SIZE = 4


def _prepared_refs(refs: torch.Tensor, dtype: torch.dtype, block: int):
    key = (id(refs), refs._version, dtype, block)
    hit = _REFS_CACHE.get(key)
    if hit is None:
        if len(_REFS_CACHE) >= REFS_CACHE_SIZE:
            _REFS_CACHE.pop(next(iter(_REFS_CACHE)))
        with torch.no_grad():
            hit = (refs, prepare_refs(refs.detach(), dtype, block))
        _REFS_CACHE[key] = hit
    return hit[1]


def kernel_available() -> bool:
    """Whether the kernel builds and loads here; on failure warns once and stays False (no retried builds)."""
    if _BUILD_FAILURES:
        return False
    try:
        load_kernel()
    except FastMatcherUnavailable as exc:
        _BUILD_FAILURES.append(str(exc))
        warnings.warn(f"{exc}; falling back to the torch matcher", RuntimeWarning, stacklevel=2)
        return False
    return True


def kernels_apply(*tensors: torch.Tensor) -> bool:
    """Whether the C++ kernels can take these inputs: not exporting or tracing (an export records torch ops), CPU
    float32 / float64, and the kernels build here (kernel_available)."""
    if torch.onnx.is_in_onnx_export() or torch.jit.is_tracing():
        return False
    if any(t.dtype not in (torch.float32, torch.float64) or t.device.type != "cpu" for t in tensors):
        return False
    return kernel_available()


class _FusedSoftMatch(torch.autograd.Function):
    """(disparity, peak) of the fused kernel from the padded image, references and block statistics (the arguments
    of matching_torch._band_reduce, for the whole image); backward by the fused backward kernel, which recomputes each
    tile's costs (nothing of the volume is stored)."""

    @staticmethod
    def forward(ctx, ir_p, refs_p, mc, vc, mo, vo, beta, cand, span, geometry, threads):
        dtype = ir_p.dtype
        b, _, h, w = mc.shape
        disp = torch.empty((b, 1, h, w), dtype=dtype)
        peak = torch.empty((b, 1, h, w), dtype=dtype)
        beta_v = float(beta)
        kernel = _entry("soft_match_prepared", dtype)
        _check_rc(kernel(irp=ir_p, mc=mc, vc=vc, refp=refs_p, mo=mo, vo=vo, cand=cand, span=span, disp=disp, peak=peak,
                         **_kernel_scalars(mc.shape, refs_p, geometry, beta_v, threads)))  # fmt: skip
        ctx.save_for_backward(ir_p, refs_p, mc, vc, mo, vo, cand)
        ctx.span = span
        ctx.geometry, ctx.beta, ctx.threads = geometry, beta_v, threads
        return disp, peak

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_disp, g_peak):
        ir_p, refs_p, mc, vc, mo, vo, cand = ctx.saved_tensors
        dtype = ir_p.dtype
        g_disp = torch.zeros_like(mc) if g_disp is None else g_disp.to(dtype).contiguous()
        g_peak = torch.zeros_like(mc) if g_peak is None else g_peak.to(dtype).contiguous()
        grads = [torch.zeros_like(t) for t in (ir_p, refs_p, mc, vc, mo, vo)]
        g_beta = torch.zeros((), dtype=dtype)
        kernel = _entry("soft_match_backward", dtype)
        g_named = dict(zip(("g_irp", "g_refp", "g_mc", "g_vc", "g_mo", "g_vo"), grads, strict=True))
        scalars = _kernel_scalars(mc.shape, refs_p, ctx.geometry, ctx.beta, ctx.threads)
        _check_rc(kernel(irp=ir_p, refp=refs_p, mc=mc, vc=vc, mo=mo, vo=vo, cand=cand, span=ctx.span, g_disp=g_disp,
                         g_peak=g_peak, **g_named, g_beta=g_beta, **scalars))  # fmt: skip
        return (*grads, g_beta, None, None, None, None)


def _kernel_scalars(shape, refs_p: torch.Tensor, geometry: tuple, beta: float, threads: int) -> dict:
    """The matcher entries' arguments after their pointers, by name: sizes, the candidates' geometry (first_col,
    n_d, block, eps, gauss), the constants. ``shape`` is the image's (B, 1, H, W)."""
    first_col, n_d, block, eps, gauss = geometry
    b, _, h, w = shape
    return {"batch": b, "h": h, "w": w, "n_sub": int(refs_p.shape[0]), "ref_w": int(refs_p.shape[-1]),
            "first_col": first_col, "n_d": n_d, "block": block, "eps": eps, "inv_area": 1.0 / (block * block),
            "beta": beta, "locate_beta": LOCATE_BETA, "gauss": gauss, "threads": threads}  # fmt: skip


def _check_rc(rc: int) -> None:
    if rc != 0:
        raise FastMatcherUnavailable(f"fast matcher: kernel refused its input ({KERNEL_ERRORS.get(rc, rc)})")


def _kernel_span(span: torch.Tensor | None, dtype: torch.dtype) -> torch.Tensor | None:
    """A (B, 1, H, W, 2) search span (matching_torch.candidate_spans) as the kernels read it: contiguous, in dtype."""
    return None if span is None else span.detach().to(dtype).contiguous()


def _fused_with_grad(ir, refs, d_min, n_d, block, beta, eps, first_shift, gauss, threads, span=None):
    """(disparity, peak) with gradients for ir, refs and beta: the shift-independent parts (standardisation,
    padding, block statistics) in torch autograd, the volume and soft-argmax in _FusedSoftMatch."""
    prep = prepare_match(ir, refs, d_min, n_d, block, first_shift)
    beta_t = torch.as_tensor(beta, dtype=ir.dtype)
    geometry = (prep.first_col, n_d, block, float(eps), gauss)
    tensors = (prep.ir_p, prep.refs_p, prep.mc, prep.vc, prep.mo, prep.vo)
    return _FusedSoftMatch.apply(*(t.contiguous() for t in tensors), beta_t, prep.cand, _kernel_span(span, ir.dtype),
                                 geometry, threads)  # fmt: skip


def fast_soft_block_match(
    ir: torch.Tensor,
    refs: torch.Tensor,
    d_min: float,
    n_d: int,
    block: int,
    beta: torch.Tensor | float,
    min_zncc: float = 0.6,
    eps: float = 1e-10,
    first_shift: int = 0,
    window_px: float = MatchingConfig.window_px,
    threads: int | None = None,
    span: torch.Tensor | None = None,
) -> MatchResult:
    """soft_block_match, fused (same arguments; no band_rows: the kernels tile by themselves); differentiable in ir,
    refs and beta. With ``span`` (soft_block_match's) a tile computes only the candidates within its pixels' spans.

    Args:
        ir: (B, 1, H, W) captured image I_c, float32 or float64.
        refs: (n_sub, H, W + P) references (see soft_block_match).
        d_min, n_d, block, beta, min_zncc, eps, first_shift, window_px: see soft_block_match.
        threads: worker threads (default: torch.get_num_threads()).
    Returns:
        MatchResult with (B, 1, H, W) disparity (px), peak ZNCC and validity, equal to soft_block_match's: the peak
        and validity exactly, the disparity to float rounding (the softmax's exp and sums round differently).
    Raises:
        ShapeError: on bad shapes or dtypes (float16 / bfloat16 are not supported).
        FastMatcherUnavailable: if the kernel cannot be built.
    """
    check_match_inputs(ir, refs, n_d, block, first_shift)
    check_span(span, ir)
    dtype = ir.dtype
    if dtype not in kernel_abi.DTYPE_SUFFIX:
        raise ShapeError(f"ir: the fast matcher takes float32 or float64, got {dtype}")
    threads = threads or torch.get_num_threads()
    gauss = 0.5 / window_px**2 if window_px > 0 else 0.0
    beta_t = torch.as_tensor(beta, dtype=dtype)
    if torch.is_grad_enabled() and any(t.requires_grad for t in (ir, refs, beta_t)):
        disp, peak = _fused_with_grad(ir, refs, d_min, n_d, block, beta_t, eps, first_shift, gauss, threads, span)
        return finish_match(disp, peak, block, min_zncc)
    kernel = _entry("soft_match", dtype)
    with torch.no_grad():
        ir_s = standardise_image(ir.detach()).contiguous()
        refs_p, mo, vo = _prepared_refs(refs, dtype, block)
        first_col, cand = candidates(ir, refs, d_min, n_d, block, first_shift)
        b, _, h, w = ir.shape
        disp = torch.empty((b, 1, h, w), dtype=dtype)
        peak = torch.empty((b, 1, h, w), dtype=dtype)
        # The reference multiplies by these as tensors of ir's dtype; the kernel casts them the same way.
        geometry = (first_col, n_d, block, eps, gauss)
        scalars = _kernel_scalars(ir.shape, refs_p, geometry, float(beta_t.detach()), threads)
        _check_rc(kernel(ir=ir_s, refp=refs_p, mo=mo, vo=vo, cand=cand, span=_kernel_span(span, dtype), disp=disp,
                         peak=peak, **scalars))  # fmt: skip
    return finish_match(disp, peak, block, min_zncc)


def fast_shade(
    points,
    normals,
    hit,
    reflectance,
    occluder_z,
    pattern,
    focal_e: float,
    baseline_m: float,
    eta_c: float,
    xi: float,
    tau: float,
    ambient: float,
    threads: int | None = None,
):
    """``capture.shade`` and the capture's depth in one pass, no gradients (``csrc/passes.cpp``, ``shade``): the
    torch path's formulas with one reciprocal of z per pixel instead of its divisions; in float32 within 5e-5 of the
    image's brightest pixel of it (a dot's edge, where the lookup coordinate's rounding shows), in float64 within
    1e-12 (tests/sim/test_capture.py).

    Args:
        points, normals: (N, 3) float32 / float64, camera frame; hit: (N,) bool; reflectance, occluder_z: (N,);
        pattern: (He, We); the scalars as ``capture.shade`` takes them.
    Returns:
        (intensity, shadow, depth), each (N,).
    Raises:
        FastMatcherUnavailable: if the kernel cannot be built, or refuses the pattern (smaller than 2 x 2).
    """
    dtype = points.dtype
    args = [t.detach().to(dtype).contiguous() for t in (points, normals, reflectance, occluder_z, pattern)]
    n = int(args[0].shape[0])
    flags = hit.detach().to(torch.uint8).contiguous()
    intensity, shadow, depth = (torch.empty(n, dtype=dtype) for _ in range(3))
    he, we = int(pattern.shape[-2]), int(pattern.shape[-1])
    rc = _entry("shade", dtype)(points=args[0], normals=args[1], hit=flags, refl=args[2], occ_z=args[3],
                                pattern=args[4], intensity=intensity, shadow=shadow, depth=depth, n=n, he=he, we=we,
                                focal_e=focal_e, baseline=baseline_m, eta_c=eta_c, xi=xi, tau=tau, ambient=ambient,
                                unit=FALLOFF_LENGTH_UNIT_M, threads=threads or torch.get_num_threads())  # fmt: skip
    if rc != 0:
        raise FastMatcherUnavailable(f"shade: kernel refused its input (pattern {we} x {he})")
    return intensity, shadow, depth


def fast_window_means(x: torch.Tensor, size: int, threads: int | None = None) -> torch.Tensor:
    """Means over the size x size window centred on each pixel, zero outside, of (..., H, W) float32 / float64 (no
    gradients): recentre._window_means by running sums in double (``csrc/passes.cpp``), equal to it to float rounding.

    Raises:
        FastMatcherUnavailable: if the kernel cannot be built, or refuses ``size`` (even).
    """
    h, w = int(x.shape[-2]), int(x.shape[-1])
    src = x.detach().contiguous()
    out = torch.empty_like(src)
    kernel = _entry("window_means", src.dtype)
    rc = kernel(x=src, out=out, n=src.numel() // max(h * w, 1), h=h, w=w, size=size,
                threads=threads or torch.get_num_threads())  # fmt: skip
    if rc != 0:
        raise FastMatcherUnavailable(f"window means: kernel refused its input (window {size})")
    return out


class _WindowMeans(torch.autograd.Function):
    """fast_window_means with a gradient: the zero-padded s x s window mean is its own adjoint (each output is 1 / s^2
    of the inputs in its window, so each input's gradient is 1 / s^2 of the upstream gradients whose windows hold it:
    the window mean of the upstream gradient, zero outside)."""

    @staticmethod
    def forward(ctx, x, size, threads):
        ctx.size, ctx.threads = size, threads
        return fast_window_means(x, size, threads)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        return fast_window_means(g.contiguous(), ctx.size, ctx.threads), None, None


def window_means_with_grad(x: torch.Tensor, size: int, threads: int | None = None) -> torch.Tensor:
    """fast_window_means, differentiable in ``x`` (the backward is the same kernel on the upstream gradient)."""
    return _WindowMeans.apply(x, size, threads)


def fast_local_plane(disparity: torch.Tensor, valid: torch.Tensor, window: int, centre: bool = True, lag: int = 1,
                     threads: int | None = None):  # fmt: skip
    """recentre.local_plane by the C++ kernel (no gradients): (g_x, g_y, d_c or None, filled, spread), (B, 1, H, W)
    each, equal to the torch version's to float rounding.

    Raises:
        FastMatcherUnavailable: if the kernel cannot be built, or refuses ``window`` (even) or ``lag``.
    """
    b, _, h, w = disparity.shape
    d = disparity.detach().contiguous()
    m = valid.to(torch.uint8).contiguous()
    out = torch.empty((5, b, 1, h, w), dtype=d.dtype)
    kernel = _entry("local_plane", d.dtype)
    rc = kernel(d=d, m=m, out=out, batch=b, h=h, w=w, size=window, lag=lag, centre=int(centre),
                threads=threads or torch.get_num_threads())  # fmt: skip
    if rc != 0:
        raise FastMatcherUnavailable(f"local plane: kernel refused its input (window {window})")
    gx, gy, d_c, filled, spread = out.unbind(0)
    return gx, gy, d_c if centre else None, filled, spread


def fast_slant_pass(ir_s, fine, plane, filled_before, disparity, valid, peak, block: int, n_sub: int, pad: int,
                    n_cand: int, consts, threads: int | None = None):  # fmt: skip
    """One pass of slanted_rematch.rematch_slanted after its plane, by the C++ kernel (no gradients): (disparity, peak),
    (B, 1, H, W), equal to slanted_rematch._one_pass's torch path to float rounding.

    Args:
        ir_s: (B, 1, H, W) standardised image; fine: (H, L) fine reference; plane: local_plane's (g_x, g_y, d_c,
            filled, spread); filled_before: the previous pass's filled share or None; disparity, valid, peak: the
            pass's inputs; block, n_sub, pad, n_cand: see slanted_rematch.slanted_costs; consts:
            slanted_rematch.pass_constants.
    Raises:
        FastMatcherUnavailable: if the kernel cannot be built, or refuses its input.
    """
    dtype = ir_s.dtype
    b, _, h, w = ir_s.shape
    with torch.no_grad():
        ins = [t.detach().to(dtype).contiguous() for t in (ir_s, fine, *plane)]
        before = None if filled_before is None else filled_before.detach().to(dtype).contiguous()
        m = valid.to(torch.uint8).contiguous()
        disp = disparity.detach().to(dtype).clone().contiguous()
        pk = peak.detach().to(dtype).clone().contiguous()
        c = (ctypes.c_double * len(consts))(*consts)
        kernel = _entry("slant_pass", dtype)
        named = dict(zip(("ir", "fine", "gx", "gy", "dc", "filled", "spread"), ins, strict=True))
        rc = kernel(**named, before=before, valid=m, disp=disp, peak=pk, batch=b, h=h, width=w,
                    length=int(fine.shape[-1]), block=block, n_sub=n_sub, pad=pad, n_cand=n_cand, consts=c,
                    threads=threads or torch.get_num_threads())  # fmt: skip
    if rc != 0:
        raise FastMatcherUnavailable(f"slanted pass: kernel refused its input ({SLANT_ERRORS.get(rc, rc)})")
    return disp, pk


class _FusedSlantedCosts(torch.autograd.Function):
    """slanted_rematch.slanted_costs by the C++ kernels (csrc/passes.cpp): forward the no-gradient pass's costs,
    backward recomputing each pixel's block sums (nothing of the (N, w, w, K) samples is stored). Inputs of one
    dtype."""

    @staticmethod
    def forward(ctx, ir_s, fine, d_c, gx, gy, bs, ys, xs, geometry):
        n, n_cand, threads = int(bs.numel()), geometry[5], geometry[6]
        cost = torch.empty((n, n_cand), dtype=ir_s.dtype)
        inside = torch.empty(n, dtype=torch.uint8)
        kernel = _entry("slanted_costs", ir_s.dtype)
        rc = kernel(ir=ir_s, fine=fine, bs=bs, ys=ys, xs=xs, dc=d_c, gx=gx, gy=gy,
                    **_slanted_sizes(ir_s, fine, n, geometry), cost=cost, inside=inside, threads=threads)  # fmt: skip
        _check_slant_rc(rc)
        ctx.save_for_backward(ir_s, fine, d_c, gx, gy, bs, ys, xs)
        ctx.geometry = geometry
        inside = inside.bool()
        ctx.mark_non_differentiable(inside)
        return cost, inside

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_cost, _g_inside):
        ir_s, fine, d_c, gx, gy, bs, ys, xs = ctx.saved_tensors
        n, n_cand, threads = int(bs.numel()), ctx.geometry[5], ctx.geometry[6]
        g_cost = torch.zeros((n, n_cand), dtype=ir_s.dtype) if g_cost is None else g_cost.to(ir_s.dtype).contiguous()
        g_ir, g_fine = torch.zeros_like(ir_s), torch.zeros_like(fine)
        g_dc, g_gx, g_gy = (torch.empty_like(d_c) for _ in range(3))
        kernel = _entry("slanted_costs_backward", ir_s.dtype)
        rc = kernel(ir=ir_s, fine=fine, bs=bs, ys=ys, xs=xs, dc=d_c, gx=gx, gy=gy, g_cost=g_cost,
                    **_slanted_sizes(ir_s, fine, n, ctx.geometry), g_ir=g_ir, g_fine=g_fine, g_dc=g_dc, g_gx=g_gx,
                    g_gy=g_gy, threads=threads)  # fmt: skip
        _check_slant_rc(rc)
        return g_ir, g_fine, g_dc, g_gx, g_gy, None, None, None, None


def _slanted_sizes(ir_s: torch.Tensor, fine: torch.Tensor, n: int, geometry: tuple) -> dict:
    """The slanted-cost entries' sizes and constants by name (``kernel_abi.SIGNATURES``)."""
    block, n_sub, pad, d_min, eps, n_cand, _ = geometry
    batch, h, w = ir_s.shape
    return {"n": n, "batch": batch, "h": h, "width": w, "length": int(fine.shape[-1]), "block": block, "n_sub": n_sub,
            "pad": pad, "n_cand": n_cand, "d_min": d_min, "eps": eps}  # fmt: skip


def _check_slant_rc(rc: int) -> None:
    if rc != 0:
        raise FastMatcherUnavailable(f"slanted costs: kernel refused its input ({SLANT_ERRORS.get(rc, rc)})")


def fused_slanted_costs(ir_s, fine, bs, ys, xs, d_c, gx, gy, block: int, n_sub: int, pad: int, d_min: float,
                        eps: float, n_cand: int, threads: int | None = None):  # fmt: skip
    """slanted_rematch.slanted_costs (same arguments, plus the candidate count) by the C++ kernels, differentiable in
    the image, the fine reference and the planes (d_c, g_x, g_y): (costs (N, K), inside (N,) bool), the costs equal to
    the torch version's to float rounding. Inputs are cast to ``ir_s``'s dtype (float32 or float64, CPU).

    Raises:
        FastMatcherUnavailable: if the kernel cannot be built, or refuses its input (a pixel too near the edge).
    """
    dtype = ir_s.dtype
    tensors = [t.to(dtype).contiguous() for t in (ir_s, fine, d_c, gx, gy)]
    index = [t.to(torch.int64).contiguous() for t in (bs, ys, xs)]
    geometry = (block, n_sub, pad, float(d_min), float(eps), n_cand, threads or torch.get_num_threads())
    return _FusedSlantedCosts.apply(*tensors, *index, geometry)
