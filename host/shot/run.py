"""The run: the job, the plan, the window on the device, each frame read (prefetched on a
thread), denoised (whole or in bands), finished and written (on a writer thread)."""
from __future__ import annotations

import dataclasses
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import pyopencl as cl

from quieten import exr, provenance
from quieten.device import Device
from quieten.errors import BadInputError, DeviceError
from quieten.progress import Progress, for_run
from quieten.recognition import unused_motion_warning
from quieten.settings import Settings, parse_bytes
from quieten.shot.inputs import (check_windows, first_bytes, frame_inputs, load_frame,
                                 log_input_defects, shot_canvas)
from quieten.shot.cameras import ShotCameras, estimated_line
from quieten.shot.job import Job, job_windows, make_job
from quieten.shot.outputs import finish_frame, needs_confidence, write_frame
from quieten.shot.plan import Plan, log_compression, make_plan
from quieten.shot.ring import (DEFAULT_RAM_SHARE, MemoryBudget, allocation_peak, band_halo,
                               default_memory_cap, device_bytes, fit_memory, largest_buffer,
                               peak_against_bound, peak_resident_bytes, resident_bytes,
                               return_freed_memory)
from quieten.shot.window import Window, denoise_in_bands
from quieten.stages.nlm_filter import CPU_TILES

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    written: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    requested: list[int] = field(default_factory=list)
    launches: dict[str, int] = field(default_factory=dict)
    plan: Plan | None = None
    seconds: float = 0.0
    frame_seconds: dict[int, float] = field(default_factory=dict)  # each frame's denoising
    # seconds the reader and writer threads spent, summed over the run: "decode" (EXR files
    # read), "prepare" (frame_inputs), "write" (write_frame: the header and the EXR encoded)
    io_seconds: dict[str, float] = field(
        default_factory=lambda: {"decode": 0.0, "prepare": 0.0, "write": 0.0})

    @property
    def complete(self) -> bool:
        return set(self.written) | set(self.skipped) >= set(self.requested)


class ShotDenoiser:
    """Owns the device, the stage programs, the ring and the order of work for one shot."""

    def __init__(self, settings: Settings, device: Device | None = None,
                 band_rows: int | None = None):
        """``band_rows``: at most this many rows per band (a check of the band path on a small
        frame, scripts/oclgrind_check.py); None: as many as the memory budget fits."""
        self.settings = settings.validate()
        self.device = device
        self.band_rows = band_rows
        self.launches: dict[str, int] = {"backward_vectors": 0, "temporal_gather": 0,
                                         "acceptance": 0, "temporal_blend": 0,
                                         "spatial_filter": 0}

    def run(self, progress=None) -> RunResult:
        """``progress``: None (the command's bar or lines), a Progress or a callable(done,
        total) (quieten.progress.for_run)."""
        t_start, peak_before = time.perf_counter(), peak_resident_bytes()
        exr.use_cpus()   # EXR chunks decoded and encoded on every CPU the job may use
        return_freed_memory()
        job = make_job(self.settings)
        result = self.result = RunResult(requested=job.requested, skipped=job.skipped)
        if not job.todo:
            result.seconds = time.perf_counter() - t_start
            return result
        plan, first = self._plan(job)
        result.plan = plan
        budget = self._budget(plan, job, first)
        rows = budget.rows
        window = Window(self.device, dataclasses.replace(plan, height=rows), self.launches)
        log.info("device memory %.1f MiB (ring of %d frames %.1f MiB)%s",
                 device_bytes(window.plan) / 2 ** 20, window.size, window.ring.nbytes() / 2 ** 20,
                 f"; frames processed in bands of {rows} rows" if rows < plan.height else "")
        log.info("%s", budget.describe())
        self._denoise_frames(job, plan, window, result, for_run(progress, len(job.todo)),
                             budget, first)
        result.launches = dict(self.launches)
        result.seconds = time.perf_counter() - t_start
        log.info("%d frame(s) written in %.2f s", len(result.written), result.seconds)
        measured = peak_against_bound(budget, peak_before)
        if measured is not None:
            (log.warning if measured[0] else log.info)("%s", measured[1])
        return result

    def _plan(self, job: Job) -> tuple[Plan, "exr.ExrImage"]:
        """The plan from the first frame to denoise, placed on the canvas of every frame on
        disk (a chunk of a farm job places its frames as the whole shot would), logged; the
        device opened."""
        s = self.settings
        check_windows(exr.read_header(job.inp.path(job.todo[0])))  # before its pixels are read
        first = exr.read_exr(job.inp.path(job.todo[0]))
        plan = make_plan(s, first, job.inp.path(job.todo[0]))
        canvas = shot_canvas(plan, job.inp, job.existing, first)   # headers only, ~1 ms a frame
        if canvas != plan.data_window:
            (x0, y0), (x1, y1) = canvas
            plan = dataclasses.replace(plan, data_window=canvas, height=y1 - y0 + 1,
                                       width=x1 - x0 + 1)
            log.info("data windows differ between frames: each frame is placed on their union "
                     "%s (display-window pixels; outside its own data window a frame has no "
                     "samples) and written back with its own data window", canvas)
        if plan.position is not None and s.zero_motion == "camera":   # the cross-frame read
            plan = dataclasses.replace(plan, cameras=ShotCameras(
                job.inp, frozenset(job.shot) & frozenset(job.existing), job.step, plan.position))
        for line in plan.describe():
            log.info("%s", line)
        log_compression(first, s.compression)
        if plan.motion is None and plan.radius > 0:
            unused_motion_warning(s, first, log)
        if self.device is None:
            self.device = Device(s.device, vector_width=s.vector_width)
        elif s.vector_width is not None:
            self.device.set_vector_width(s.vector_width)
        log.info("device %s", self.device.info.describe())
        log.info("device shape: %s", self.device.shape.describe())
        plan = dataclasses.replace(plan, nlm_tiles=CPU_TILES and self.device.shape.group is None)
        return plan, first

    # ------------------------------------------------------------------ the frames
    def _denoise_frames(self, job: Job, plan: Plan, window: Window, result: RunResult,
                        progress: Progress, budget: MemoryBudget, first) -> None:
        """Each frame in turn: its window loaded (each frame read once, prefetched; ``first``,
        the first frame to write as _plan decoded it, not decoded again), stages 1-4 on the
        device (whole or in bands), the steps after them, written on a thread."""
        s, step = self.settings, job.step
        needed, load_order, absent = job_windows(job, s, plan.radius)
        sizes = provenance.input_sizes(job.inp, load_order)  # before any write (docs/farm.md)
        banded = window.plan.height < plan.height
        reader = ThreadPoolExecutor(1, thread_name_prefix="quieten-read")
        writer = ThreadPoolExecutor(1, thread_name_prefix="quieten-write")
        pending_reads, pending_writes, frames = {}, [], {}
        # with overlap, the next frames decode and the last result encodes while the device
        # works; as many as the memory budget allows (fit_memory)
        prefetch, max_pending_writes = budget.prefetch, budget.pending
        keep_guides = s.finish != "none"   # the finisher reads the centre frame's guides
        confidence = needs_confidence(plan, s)   # else stage 2b's counts are not read back
        next_read = 0  # load_order[:next_read] are read or being read: each frame once per run
        try:
            for f in job.todo:
                window.evict_before(needed[f][0])
                frames = {g: fi for g, fi in frames.items() if g >= needed[f][0]}
                upto = min(max(load_order.index(g) for g in needed[f]) + 1 + prefetch,
                           len(load_order))
                while next_read < upto:
                    g = load_order[next_read]
                    # the first frame's window holds it: held until then, it is counted there
                    image, first = (first, None) if g == job.todo[0] else (None, first)
                    pending_reads[g] = reader.submit(_timed_load, plan, s, job.inp, g, image,
                                                     result.io_seconds)
                    next_read += 1
                for g in needed[f]:
                    if g not in frames:
                        frames[g] = pending_reads.pop(g).result()
                        log_input_defects(frames[g], plan)
                        if not banded:  # whole frames: each is uploaded once, as it enters
                            window.insert(frames[g], step, frames.get(g - step))
                        # the ring holds them now, or each band makes its rows from the image
                        frames[g].release_planes(keep_guides, bands=banded)
                t0 = time.perf_counter()
                window.choose([frames[g] for g in needed[f]])  # from its own window (farm.md)
                if banded:
                    denoised, counts = denoise_in_bands(window, plan, s, frames, needed[f], f,
                                                        step, confidence)
                else:
                    denoised, counts = window.denoise(f, step, confidence)
                finish_frame(plan, s, frames[f], denoised, counts)
                result.frame_seconds[f] = time.perf_counter() - t0
                pending_writes.append(writer.submit(
                    _timed_write, result.io_seconds, s, self.device.info.name, frames[f].image,
                    job.out.path(f), f, result.frame_seconds[f], absent.get(f),
                    provenance.inputs_attribute(job.inp, needed[f], sizes),
                    estimated_line(plan, frames[f].estimate)))
                # a bounded number of frames wait on the writer: memory stays O(window)
                while len(pending_writes) > max_pending_writes:
                    result.written.append(pending_writes.pop(0).result())
                    progress.update(len(result.written))
            while pending_writes:
                result.written.append(pending_writes.pop(0).result())
                progress.update(len(result.written))
        except cl.Error as exc:
            raise DeviceError(f"device failure on {self.device.info.name}: {exc}") from exc
        finally:
            for fut in pending_reads.values():
                fut.cancel()
            reader.shutdown(wait=True, cancel_futures=True)
            writer.shutdown(wait=True)
            # a run that fails still reports the frames it did write (farm.run_chunk)
            for fut in pending_writes:
                if not fut.cancelled() and fut.exception() is None:
                    result.written.append(fut.result())
        progress.done()

    def _budget(self, plan: Plan, job: Job, first) -> MemoryBudget:
        """The run's memory: every buffer counted (MemoryBudget), then the frames in flight and
        the band rows that fit --max-memory (the process), --max-device-memory, the device's
        memory and its largest allocation; decided before the ring or any frame is allocated."""
        s, info = self.settings, self.device.info
        decoded = first_bytes(first)
        baseline = max(resident_bytes() - decoded, 0)
        fi, making = allocation_peak(  # its planes, measured, and their peak while made
            lambda: load_frame(plan, s, job.inp, job.todo[0], image=first))
        planes = fi.plane_bytes()
        del fi
        px = plan.height * plan.width
        output = 2 * 4 * px * sum(len(p.channels) + 1 for p in plan.passes)
        reads = len({f + k * job.step for f in job.todo for k in range(-plan.radius,
                                                                          plan.radius + 1)}
                    & set(job.existing))
        budget = MemoryBudget(baseline, decoded, planes, output, device_bytes(plan, 1),
                              plan.height, 2 * plan.radius + 1, info.host_unified, reads,
                              neighbour=int(plan.cameras is not None), making=making)
        device_cap = int(0.8 * info.global_mem)
        if s.max_device_memory:
            device_cap = min(device_cap, parse_bytes(s.max_device_memory))
        cap = parse_bytes(s.max_memory) if s.max_memory else None
        default = None if cap is not None else default_memory_cap(info.host_unified)
        # bands need their halo (the still shot's; motion widens it per frame, denoise_in_bands)
        min_rows = min(max(16, 2 * band_halo(plan, 0.0) + 1), plan.height)
        try:
            budget = fit_memory(budget, cap or default, device_cap, s.io_overlap, min_rows)
        except BadInputError:
            if default is None:
                raise
            budget = fit_memory(budget, None, device_cap, s.io_overlap, min_rows)
            default = None
        if default is not None and (budget.banded or (s.io_overlap and not budget.prefetch)):
            log.info("no --max-memory: the run keeps to %.0f %% of this machine's RAM (%.1f "
                     "GiB), the device's memory being the host's", 100 * DEFAULT_RAM_SHARE,
                     default / 2 ** 30)
        rows = budget.rows if self.band_rows is None else min(budget.rows, self.band_rows)
        while rows > 16 and largest_buffer(plan, rows) > info.max_alloc:
            rows -= max(rows // 16, 1)
        if largest_buffer(plan, rows) > info.max_alloc:
            raise BadInputError(f"the device's largest allocation {info.max_alloc / 2 ** 20:.1f} "
                                "MiB is too small for bands of 16 rows of this shot")
        return dataclasses.replace(budget, rows=rows)


def _timed_load(plan: Plan, settings: Settings, pattern, frame: int, image, seconds: dict):
    """load_frame on the reader thread, its decode and preparation timed apart into
    ``seconds`` (RunResult.io_seconds; the first frame's decode was _plan's, not counted)."""
    t0 = time.perf_counter()
    image = exr.read_exr(pattern.path(frame)) if image is None else image
    t1 = time.perf_counter()
    fi = frame_inputs(plan, settings, image, frame)
    seconds["decode"] += t1 - t0
    seconds["prepare"] += time.perf_counter() - t1
    return fi


def _timed_write(seconds: dict, *args):
    """write_frame on the writer thread, timed into ``seconds["write"]``."""
    t0 = time.perf_counter()
    try:
        return write_frame(*args)
    finally:
        seconds["write"] += time.perf_counter() - t0


def denoise(settings: Settings, device: Device | None = None, progress=None) -> RunResult:
    """Denoise a shot as ``quieten denoise`` does; returns what was written."""
    return ShotDenoiser(settings, device).run(progress)
