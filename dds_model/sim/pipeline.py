"""The DDS pipeline: capture -> sensed IR -> soft block matching with sub-pixel references -> depth -> post-process.

Each stage returns a frozen result (``Captured``, ``Sensed``, ``Matched``, ``Depth``, ``SimResult``), and
``DDSPipeline.run`` is the one place that orders them: the torch path (``forward``, ``sense``), the onnxruntime path
(``dds_export.ort_backend``, which swaps ``after_sensing`` for its exported graph of it) and the benchmark all call it.
Only composes the stages (like PyTorch3D's ``MeshRenderer(rasterizer, shader)``). Every learnable parameter is a torch
parameter, each a row of the parameter table (``dds_model.config.parameters``: its name, file key and coordinate):
``capture.xi``, ``capture.eta_c``, ``capture.mu_n``, ``capture.sigma_n``, ``capture.pattern.image``, ``matcher.beta``,
the post-process's (``post.sigma_m`` or the conv weights) and the extensions' (``extensions.NAME.coords.KEY``);
``to_sensor`` writes the scalar ones back into a sensor.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

import torch
from torch import nn

from dds_model.base.conventions import disparity_to_depth
from dds_model.config import SensorConfig, parameters
from dds_model.sim import extensions
from dds_model.sim.capture import Capture
from dds_model.sim.matcher import SoftBlockMatcher
from dds_model.sim.matching_torch import candidate_spans, finish_match
from dds_model.sim.postprocess import PostProcess
from dds_model.sim.recentre import recentre_on_slope
from dds_model.sim.references import References
from dds_model.sim.scene import MitsubaScene
from dds_model.sim.slanted_rematch import rematch_slanted

# A pixel whose centre is more likely shadowed than lit gets no depth (the device sees no pattern there).
SHADOW_INVALID_ABOVE = 0.5


@dataclass(frozen=True)
class Captured:
    """Stage 1, the geometry (ray tracing and shading): noise-free maps, each (B, 1, H, W)."""

    ir_clean: torch.Tensor  # noise-free IR image, intensity units
    depth_clean: torch.Tensor  # noise-free depth, metres, 0 where no surface
    shadow: torch.Tensor  # soft shadow probability


@dataclass(frozen=True)
class Sensed:
    """Stage 2, what the camera records: the IR image after the ``ir`` stage extensions and f_n (B, 1, H, W), with the
    maps the later stages read. ``depth_clean`` is None only inside an export whose post-process does not read it."""

    ir: torch.Tensor  # captured IR image I_c, intensity units
    shadow: torch.Tensor  # soft shadow probability
    depth_clean: torch.Tensor | None  # noise-free depth, metres (the conv post-process reads it, A.1)
    spans: torch.Tensor | None = None  # each pixel's search span (``DDSPipeline.search_spans``) if computed already


@dataclass(frozen=True)
class Matched:
    """Stage 3, soft block matching and validity, each (B, 1, H, W)."""

    disparity: torch.Tensor  # the matcher's soft disparity, px, 0 where it did not match
    valid: torch.Tensor  # bool: matched, lit, in range
    peak: torch.Tensor  # best ZNCC


@dataclass(frozen=True)
class Depth:
    """Stage 4, depth through the ``disparity`` and ``depth`` stage extensions, each (B, 1, H, W), 0 where invalid."""

    depth: torch.Tensor  # metres
    disparity: torch.Tensor  # px, after the disparity extensions
    valid: torch.Tensor  # bool
    peak: torch.Tensor  # best ZNCC


@dataclass(frozen=True)
class SimResult:
    """Stage 5, the post-processed frame batch. Every tensor is (B, 1, H, W)."""

    depth: torch.Tensor  # simulated depth, metres, 0 where invalid
    valid: torch.Tensor  # bool
    ir: torch.Tensor  # captured IR image I_c, intensity units
    depth_clean: torch.Tensor  # noise-free depth, metres, 0 where no surface
    shadow: torch.Tensor  # soft shadow probability
    disparity: torch.Tensor  # soft disparity, px, 0 where invalid
    peak: torch.Tensor  # best ZNCC


@dataclass
class StageCache:
    """The stages up to the matcher (sense, match), memoised for ``DDSPipeline.run(..., cache=, key=)``: a sensor that
    differs from an earlier one only after the matcher (its ``disparity`` and ``depth`` extensions, its post-process)
    reuses that one's matched frames, and its run costs the depth and post-process stages alone (``dds diagnose``'s
    after-matcher candidates, dozens of fits on the same frames).

    An entry is found by what those stages read: the captured frames (the caller's ``key``, which names them: the
    cache does not compare images), the sensor up to the matcher (``DDSPipeline.matcher_key``: its settings and the
    current values of its parameters) and the generator's state on entry. It holds the sensed IR image, the matched
    frames and the generator's state on exit: the sensor noise is a function of the state it starts from, and a run
    that finds an entry leaves its generator where the sense stage would have, so the post-process draws what an
    uncached ``run`` draws. Entries are computed without gradients and kept until the cache is dropped."""

    entries: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.entries)


# What runs after the IR stage: (sensed, window, time_s, generator) -> SimResult. ``DDSPipeline.after_sensing`` in
# torch; an exported graph of that same method in onnxruntime (dds_export.ort_backend.OrtMatcher.after_sensing).
AfterSensing = Callable[[Sensed, "tuple[int, int]", "torch.Tensor | None", "torch.Generator | None"], SimResult]


class DDSPipeline(nn.Module):
    """Z = G(Phi): a scene and a camera pose in, a realistic depth scan out.

    Args:
        cfg: the sensor.
    """

    def __init__(self, cfg: SensorConfig):
        super().__init__()
        self.cfg = cfg
        self.d_min, self.d_max = cfg.disparity_range
        self.n_d = self.d_max - self.d_min + 1
        m = cfg.matching
        if m.slanted_rematch and not m.slope_window_px:
            raise ValueError("matching.slanted_rematch needs matching.slope_window_px (its planes' window), which is 0")
        self.capture = Capture(cfg)
        self.references = References(cfg, self.d_min, self.n_d)
        self.matcher = SoftBlockMatcher(
            self.d_min, self.n_d, cfg.block_size_px, cfg.beta, m.min_zncc, m.eps, m.band_rows, m.window_px
        )
        self.post = PostProcess(cfg.postprocess)
        self.extensions = extensions.build(cfg)

    def to_sensor(self) -> SensorConfig:
        """The sensor this pipeline now is: ``DDSPipeline(sensor)``'s inverse, every scalar parameter of the table
        (extensions included) written back by its file key.

        A tensor that still holds the sensor's value (exactly, or as the float32 it was built as) keeps the sensor's
        exact value, so ``DDSPipeline(sensor).to_sensor() == sensor``. Images and network weights (the pattern, the
        conv post-process) are not sensor-file values: a checkpoint holds them.
        """
        values = {}
        for row in parameters.PARAMETERS.values():
            if row.file_key is None or (row.extension is not None and row.extension not in self.extensions):
                continue
            try:
                tensor = self.get_parameter(row.module[0]).detach()
            except AttributeError:  # not part of this pipeline (sigma_m of a post-process that is not "normal")
                continue
            nominal = parameters.value_of(self.cfg, row.file_key)
            built = nominal if row.holds == parameters.VALUE else row.start(float(nominal))
            if float(tensor) in (built, float(torch.tensor(built, dtype=torch.float32))):
                continue
            values[row.file_key] = float(tensor if row.holds == parameters.VALUE else row.from_coordinate(tensor))
        return parameters.with_values(self.cfg, values)

    def search_window(self, depth_clean: torch.Tensor) -> tuple[int, int]:
        """(first shift, shifts) covering the frame's z-buffer range (paper 3.1.1), or the full range."""
        if not self.cfg.matching.zbuffer_range:
            return 0, self.n_d
        surface = depth_clean > 0
        if not bool(surface.any()):
            return 0, self.n_d
        z_max = float(depth_clean.detach().amax())  # misses are 0: below any surface
        z_min = float(torch.where(surface, depth_clean.detach(), torch.full_like(depth_clean, math.inf)).amin())
        fb = self.cfg.focal_baseline
        lo = max(self.d_min, math.floor(fb / z_max) - 1)
        hi = min(self.d_max, math.ceil(fb / z_min) + 1)
        # Every surface nearer than the range (or every one beyond it): the window's end of the range, not shifts
        # past the references.
        lo = min(lo, self.d_max)
        return lo - self.d_min, max(1, hi - lo + 1)

    def search_spans(self, depth_clean: torch.Tensor | None) -> torch.Tensor | None:
        """Each pixel's search span within the window (matching_torch.candidate_spans) with ``zbuffer_local_px``, else
        None (or without a z-buffer)."""
        margin = self.cfg.matching.zbuffer_local_px
        if not (margin and self.cfg.matching.zbuffer_range) or depth_clean is None:
            return None
        return candidate_spans(depth_clean, self.cfg.focal_baseline, self.cfg.block_size_px, margin)

    # ---- the stages, in order: capture -> sense -> match -> depth -> post. ``run`` is the one place that orders
    # them (``after_sensing`` the part an export bakes); every other method here is one stage or a view of them.

    def run(
        self,
        cap: Captured,
        time_s: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        after_sensing: AfterSensing | None = None,
        sensed: Sensed | None = None,
        cache: StageCache | None = None,
        key: Hashable = None,
    ) -> SimResult:
        """Everything after the geometry: the IR stage (extensions, f_n), then matching, depth and post-process.

        Args:
            cap: noise-free captures (``capture_stage``).
            time_s: optional (B,) seconds since the capture started (time-dependent extensions).
            generator: torch generator for all noise (determinism).
            after_sensing: what runs matching + depth + post-process (default: this pipeline's torch stages; the
                onnxruntime backend passes its exported graph of the same method).
            sensed: ``sense_stage(cap, generator)`` when it ran already (the node's capture worker draws it ahead,
                frame after frame from the same generator, where the post-process draws nothing).
            cache: reuse the sense and match stages' results from ``cache`` (``StageCache``) where their inputs are
                unchanged; needs ``key`` (a hashable name of ``cap``'s frames) and ``generator``. The stages up to the
                matcher then give no gradient (an error if one of their parameters asks for one).
            key: what names ``cap``'s frames in ``cache``.
        Returns:
            SimResult with (B, 1, H, W) tensors.
        """
        if cache is not None:
            if after_sensing is not None or sensed is not None:
                raise ValueError("run: a cached run computes its own sensed and matched frames (no after_sensing)")
            sensed, matched = self._cached_matched(cap, generator, cache, key)
            return self.after_matching(matched, sensed, time_s, generator)
        sensed = self.sense_stage(cap, generator) if sensed is None else sensed
        window = self.search_window(cap.depth_clean)
        return (after_sensing or self.after_sensing)(sensed, window, time_s, generator)

    def _cached_matched(self, cap: Captured, generator, cache: StageCache, key) -> tuple[Sensed, Matched]:
        """``run``'s sense and match stages through ``cache``."""
        if key is None or generator is None:
            raise ValueError("run: a cached run needs the key of its frames and a generator (the entry's inputs)")
        params = self._up_to_matcher()
        if torch.is_grad_enabled() and any(p.requires_grad for _, p in params):
            raise ValueError("run: a cached run gives no gradient to the stages up to the matcher, and one of their "
                             "parameters requires it (set requires_grad False, or run without a cache)")  # fmt: skip
        entry_key = (key, self.matcher_key(params), bytes(generator.get_state().numpy()))
        if entry_key not in cache.entries:
            with torch.no_grad():
                sensed = self.sense_stage(cap, generator)
                matched = self.match_stage(sensed, self.search_window(cap.depth_clean))
            cache.entries[entry_key] = (sensed.ir, matched, generator.get_state())
        else:
            generator.set_state(cache.entries[entry_key][2])  # where the sense stage leaves it
        ir, matched, _ = cache.entries[entry_key]
        return Sensed(ir, cap.shadow, cap.depth_clean), matched

    def _up_to_matcher(self):
        """(name, parameter) of the stages up to the matcher: all but the post-process's and the extensions' that act
        after the matcher."""
        after = tuple(f"extensions.{n}." for n, e in self.extensions.items() if e.stage != "ir")
        return [(n, p) for n, p in self.named_parameters() if not n.startswith(("post.", *after))]

    def matcher_key(self, params=None) -> str:
        """What the stages up to the matcher depend on, as text: the sensor without its post-process and its
        after-matcher extensions, and a digest of those stages' current parameter values (recomputed when one of
        them changes in place). ``params``: ``_up_to_matcher()`` when the caller has it."""
        params = self._up_to_matcher() if params is None else params
        versions = tuple((n, p._version) for n, p in params)
        memo = getattr(self, "_matcher_key_memo", None)
        if memo is None or memo[0] != versions:
            ir = {n: b for n, b in self.cfg.extensions.items() if self.extensions[n].stage == "ir"}
            up_to = self.cfg.replace(postprocess=type(self.cfg.postprocess)(), extensions=ir, source="")
            digest = hashlib.sha1()
            for n, p in params:
                digest.update(n.encode())
                digest.update(p.detach().cpu().contiguous().numpy().tobytes())
            text = json.dumps(dataclasses.asdict(up_to), sort_keys=True, default=str) + digest.hexdigest()
            memo = self._matcher_key_memo = (versions, text)
        return memo[1]

    def after_sensing(self, sensed: Sensed, window=None, time_s=None, generator=None, refs=None) -> SimResult:
        """Matching -> depth -> post-process of sensed images (what ``dds export`` bakes into a graph).

        Args:
            sensed: the IR stage's output.
            window: (first shift, shifts) search window, or a (2,) int64 tensor of them (an exported graph's input);
                None: the full range.
            time_s: optional (B,) seconds (time-dependent extensions).
            generator: noise of the ``normal`` post-process.
            refs: (n_sub, H, W + P) references (default: rendered from the current parameters).
        """
        return self.after_matching(self.match_stage(sensed, window, refs), sensed, time_s, generator)

    def after_matching(self, matched: Matched, sensed: Sensed, time_s=None, generator=None) -> SimResult:
        """Depth -> post-process of matched frames (``sensed``: the frames they were matched from)."""
        return self.post_stage(self.depth_stage(matched, time_s), sensed, generator)

    def sensed_capture(self, scene: MitsubaScene, rotation, translation, generator=None) -> tuple[Captured, Sensed]:
        """Stages 1 and 2 of a frame (capture, then sense with ``generator``'s noise) and each pixel's search span:
        what ``run`` takes as its ``sensed`` (the node's capture worker runs this one frame ahead)."""
        cap = self.capture_stage(scene, rotation, translation)
        sensed = self.sense_stage(cap, generator)
        return cap, dataclasses.replace(sensed, spans=self.search_spans(sensed.depth_clean))

    def capture_stage(self, scene: MitsubaScene, rotation, translation, offsets=None) -> Captured:
        """Stage 1: noise-free captures of frames ((3, 3) or (B, 3, 3) rotations, (3,) or (B, 3) translations, m)."""
        rots = rotation.reshape(-1, 3, 3)
        trans = translation.reshape(-1, 3)
        caps = [self.capture(scene, r, t, offsets, noise=False) for r, t in zip(rots, trans, strict=True)]
        return Captured(*(torch.cat([getattr(c, k) for c in caps]) for k in ("ir", "depth_clean", "shadow")))

    def sense_stage(self, cap: Captured, generator: torch.Generator | None = None) -> Sensed:
        """Stage 2: what the camera records, the ``ir`` stage extensions then f_n.

        Frames are drawn one after another, so a batch gets the same noise as the frames one by one.
        """
        ctx = extensions.StageContext(None, generator)
        out = []
        for b in range(cap.ir_clean.shape[0]):
            x = extensions.apply_stage(self.extensions, "ir", cap.ir_clean[b : b + 1], None, ctx)
            out.append(self.capture.add_noise(x, generator))
        return Sensed(torch.cat(out), cap.shadow, cap.depth_clean)

    def match_stage(self, sensed: Sensed, window=None, refs: torch.Tensor | None = None) -> Matched:
        """Stage 3: soft block matching (within ``window``, see ``after_sensing``) and validity."""
        refs = self.references(self.capture) if refs is None else refs
        spans = self.search_spans(sensed.depth_clean) if sensed.spans is None else sensed.spans
        m = self.matcher(sensed.ir, refs, window, spans)
        disparity, slope_window = m.disparity, self.cfg.matching.slope_window_px
        valid, peak, mc = m.valid, m.peak, self.cfg.matching
        if mc.slanted_rematch:  # supersedes the slope pass (alone on gentle slopes, it changes their noise by <= 3 %)
            disparity, peak = rematch_slanted(sensed.ir, refs, disparity, valid, peak, self.d_min,
                                              self.cfg.block_size_px, slope_window, self.matcher.beta, mc.window_px,
                                              mc.min_zncc, mc.eps)  # fmt: skip
            m = finish_match(disparity, peak, self.cfg.block_size_px, mc.min_zncc)  # the matcher's validity rule
            disparity, valid = m.disparity, m.valid
        elif slope_window:
            disparity = recentre_on_slope(sensed.ir, disparity, valid, self.cfg.block_size_px, slope_window)
        return Matched(disparity, self.validity(valid, disparity, sensed.shadow), peak)

    def depth_stage(self, matched: Matched, time_s=None) -> Depth:
        """Stage 4: the matcher's disparity (px) -> depth (m) through the ``disparity`` and ``depth`` extensions."""
        depth, disparity = self.to_depth(matched.disparity, matched.valid, time_s)
        return Depth(depth, disparity, matched.valid, matched.peak)

    def post_stage(self, d: Depth, sensed: Sensed, generator=None) -> SimResult:
        """Stage 5: the post-process (validity is the matcher's decision: 0 where invalid)."""
        depth = self.post(d.depth, sensed.depth_clean, sensed.shadow, d.valid, generator)
        depth = torch.where(d.valid, depth, torch.zeros_like(depth))
        return SimResult(depth, d.valid, sensed.ir, sensed.depth_clean, sensed.shadow, d.disparity, d.peak)

    # ---- the stages' parts, and matching against given references (the benchmark) as a view of the stages.

    def validity(self, matched: torch.Tensor, disparity: torch.Tensor, shadow: torch.Tensor) -> torch.Tensor:
        """A pixel has depth when it matched, is lit and its disparity is in range (all (B, 1, H, W))."""
        in_range = (disparity >= self.d_min) & (disparity <= self.d_max + 1.0)
        return matched & (shadow <= SHADOW_INVALID_ABOVE) & in_range

    def to_depth(self, disparity: torch.Tensor, valid: torch.Tensor, time_s=None):
        """The matcher's disparity (px) -> (depth m, disparity px) through the ``disparity`` and ``depth`` stage
        extensions; both 0 where invalid. (B, 1, H, W)."""
        ctx = extensions.StageContext(time_s)
        disparity = extensions.apply_stage(self.extensions, "disparity", disparity, valid, ctx)
        disparity = torch.where(valid, disparity, torch.zeros_like(disparity))
        depth = disparity_to_depth(disparity, self.cfg.focal_baseline)
        return extensions.apply_stage(self.extensions, "depth", depth, valid, ctx), disparity

    def match_with(self, refs: torch.Tensor, ir: torch.Tensor, shadow: torch.Tensor, window=None, time_s=None,
                   depth_clean=None):  # fmt: skip
        """Stages 3-4 against given references: (depth, valid, disparity, peak), (B, 1, H, W); ``depth_clean`` (the
        z-buffer) gives the per-pixel search spans of ``zbuffer_local_px``."""
        d = self.depth_stage(self.match_stage(Sensed(ir, shadow, depth_clean), window, refs), time_s)
        return d.depth, d.valid, d.disparity, d.peak

    def forward(
        self,
        scene: MitsubaScene,
        rotation: torch.Tensor,
        translation: torch.Tensor,
        offsets: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        time_s: torch.Tensor | None = None,
    ) -> SimResult:
        """Simulate frames: ``run`` on ``capture_stage``.

        Args:
            scene: the Mitsuba scene.
            rotation: (3, 3) or (B, 3, 3) camera optical frame to world.
            translation: (3,) or (B, 3) camera centre, world frame, metres.
            offsets: optional ObjectMotion (or (N_obj, 3) object translations) to differentiate the scene through.
            generator: torch generator for all noise (determinism).
            time_s: optional (B,) seconds since the capture started (time-dependent extensions).
        Returns:
            SimResult with (B, 1, H, W) tensors.
        """
        return self.run(self.capture_stage(scene, rotation, translation, offsets), time_s, generator)
