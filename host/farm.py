"""``quieten farm``: a shot split into frame-range chunks, run on a Dask distributed cluster.

Each chunk is exactly ``denoise(Settings(..., frames=chunk))`` run by a worker: the pipeline
reads up to r frames of context beyond each end of the chunk, so any chunking writes the same
bytes as one whole-shot run on the same device. Workers write their frames straight to the
shared output path (atomic renames); only small per-chunk reports travel back to the client.

- ``scheduler=None``: a ``distributed.LocalCluster`` with one worker process per OpenCL device
  (GPUs if there are any, else every device), or ``workers`` processes, one thread each.
- ``scheduler='tls://host:8786'``: an existing cluster, with TLS (``settings.tls_*``); a plain
  ``tcp://`` address on another machine needs ``settings.trust_network`` (docs/farm.md,
  Security); ``workers`` = how many to wait for. A local cluster listens on 127.0.0.1 only.
- Every worker process opens its own OpenCL context (a ``Device`` is never pickled), once per
  worker thread, and keeps it for the chunks that follow (kernel programs are built once).
- A failed chunk is run again up to ``retries`` times, with ``skip_existing`` so the frames its
  failed attempt did write are kept; each chunk is reported with its frames, error and exit code.

Dask is an optional extra (``pip install quieten[farm]``); the core install never imports it.
"""
from __future__ import annotations

import argparse
import dataclasses
import ipaddress
import logging
import os
import socket
import sys
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, field

from quieten import args, errors
from quieten.device import ENV_DEVICE, Device, all_devices
from quieten.errors import BadInputError, DeviceError, QuietenError, printable
from quieten.frames import FramePattern, frames_text, parse_frames
from quieten.progress import Progress
from quieten.settings import Settings
from quieten.shot.job import check_output_is_not_input, shot_frames
from quieten.shot.run import ShotDenoiser

log = logging.getLogger(__name__)

EVENT_TOPIC = "quieten-farm"      # workers announce chunk starts on this Dask event topic
DEFAULT_CHUNK = 10
WORKER_WAIT_S = 120.0             # how long to wait for an external cluster's workers


def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise BadInputError("quieten farm needs Dask distributed, an optional extra: "
                            "pip install quieten[farm]") from None
    return distributed


# ------------------------------------------------------------------------------------ chunks
def requested_frames(settings: Settings) -> list[int]:
    """The frames a farm run writes: ``settings.frames``, else every input frame on disk."""
    if settings.frames:
        return parse_frames(settings.frames)
    if settings.shot_range:
        return parse_frames(settings.shot_range)
    existing = FramePattern(settings.input).existing_frames()
    if not existing:
        raise BadInputError(f"{settings.input}: no frames found")
    return existing


def split_chunks(frames: list[int], chunk_size: int) -> list[list[int]]:
    """Consecutive runs of ``chunk_size`` frames of the (sorted) requested frames."""
    if not isinstance(chunk_size, int) or chunk_size < 1:
        raise BadInputError(f"option --chunk-size: {chunk_size!r} is not a positive integer (frames)")
    return [frames[i:i + chunk_size] for i in range(0, len(frames), chunk_size)]


# ----------------------------------------------------------------------------- on the worker
_assigned = {"device": None}     # device spec given to this worker process by the client
_local = threading.local()       # one OpenCL context per worker thread, reused across chunks


def _assign_device(spec: str | None) -> str | None:
    """Run on one worker (``Client.run``): the device this process uses unless --device says."""
    _assigned["device"] = spec
    return spec


def _worker_device(spec: str | None):
    cache = getattr(_local, "devices", None)
    if cache is None:
        cache = _local.devices = {}
    if spec not in cache:
        cache[spec] = Device(spec)
    return cache[spec]


def _drop_device(spec: str | None) -> None:
    # after a device failure the next attempt opens a fresh context instead of the broken one
    getattr(_local, "devices", {}).pop(spec, None)


def _worker_logging() -> None:
    # worker processes have no handler for "quieten": without one the per-frame lines are lost
    package = logging.getLogger("quieten")  # every quieten module's logger is a child of it
    if not package.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(asctime)s quieten[worker %(process)d] %(levelname)s: "
                                         "%(message)s", datefmt="%Y-%m-%dT%H:%M:%S"))
        package.addHandler(h)
        package.setLevel(logging.INFO)
        package.propagate = False


def _silent(done: int, total: int) -> None:
    """A chunk's progress: the client reports the farm's, not each worker."""


def _worker_address() -> str:
    try:
        from distributed import get_worker
        return get_worker().address
    except Exception:  # not inside a Dask worker (a direct call in a test)
        return "local"


def _announce(msg: dict) -> None:
    try:
        from distributed import get_worker
        get_worker().log_event(EVENT_TOPIC, msg)
    except Exception:  # best effort: a missing start line never fails a chunk
        pass


def run_chunk(settings: Settings, index: int, frames: str, attempt: int) -> dict:
    """One chunk on a worker: ``denoise`` of ``frames``; a report dict, never an exception."""
    _worker_logging()
    worker = _worker_address()
    _announce({"index": index, "frames": frames, "attempt": attempt, "worker": worker})
    t0 = time.perf_counter()
    spec = settings.device if settings.device not in (None, "") else _assigned["device"]
    report = {"index": index, "attempt": attempt, "worker": worker, "ok": False, "written": [],
              "skipped": [], "device": "", "error": None, "exit_code": errors.EXIT_OK,
              "traceback": None}
    den = None
    try:
        device = _worker_device(spec)
        report["device"] = device.info.describe()
        # a retry keeps the frames the failed attempt completed (atomic renames: whole files)
        run = dataclasses.replace(settings, frames=frames,
                                  skip_existing=settings.skip_existing or attempt > 1)
        den = ShotDenoiser(run, device=device)
        res = den.run(progress=_silent)  # the client reports the farm's progress, not each worker
        report.update(written=list(res.written), skipped=list(res.skipped), ok=res.complete)
        if not res.complete:
            missing = sorted(set(res.requested) - set(res.written) - set(res.skipped))
            report.update(error=f"frames not written: {frames_text(missing)}",
                          exit_code=errors.EXIT_IO)
    except QuietenError as exc:
        if isinstance(exc, DeviceError):
            _drop_device(spec)
        report.update(error=str(exc), exit_code=exc.exit_code)
    except Exception as exc:  # a bug: keep the traceback for the report
        report.update(error=f"internal error: {type(exc).__name__}: {exc}",
                      exit_code=errors.EXIT_INTERNAL, traceback=traceback.format_exc())
    partial = getattr(den, "result", None)
    if not report["ok"] and partial is not None:  # what the failed attempt did write
        report.update(written=list(partial.written), skipped=list(partial.skipped))
    report["seconds"] = time.perf_counter() - t0
    return report


# ----------------------------------------------------------------------------- on the client
@dataclass
class ChunkResult:
    index: int                       # 1-based, in frame order
    frames: list[int]
    spec: str                        # the --frames text the chunk ran with
    ok: bool = False
    attempts: int = 0
    written: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    seconds: float = 0.0             # of the last attempt, on its worker
    worker: str = ""
    device: str = ""
    error: str | None = None
    exit_code: int = errors.EXIT_OK
    traceback: str | None = None


@dataclass
class FarmResult:
    chunks: list[ChunkResult]
    seconds: float = 0.0
    workers: int = 0

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.chunks)

    @property
    def failed(self) -> list[ChunkResult]:
        return [c for c in self.chunks if not c.ok]

    @property
    def written(self) -> list[int]:
        return sorted(f for c in self.chunks for f in c.written)

    @property
    def skipped(self) -> list[int]:
        return sorted(f for c in self.chunks for f in c.skipped)

    @property
    def exit_code(self) -> int:
        """0 when every chunk succeeded, else the exit code of the first failed chunk."""
        failed = self.failed
        return failed[0].exit_code if failed else errors.EXIT_OK


def _local_device_specs(settings: Settings) -> list[str | None]:
    """One device spec per local worker: each GPU, else each device (a CPU under PoCL)."""
    if settings.device not in (None, ""):
        return [None]  # every worker uses --device
    if os.environ.get(ENV_DEVICE):
        return [None]
    devices = [info for info, _ in all_devices()]
    gpus = [i for i in devices if i.type == "GPU"]
    return [str(i.index) for i in (gpus or devices)]


LOCAL_HOST = "127.0.0.1"  # a local cluster's scheduler, workers (and no dashboard) bind here only


def _is_this_machine(host: str) -> bool:
    """True when ``host`` resolves only to loopback addresses or to this machine's own."""
    try:
        addrs = {a[4][0] for a in socket.getaddrinfo(host, None)}
    except OSError:
        return False
    own = set()
    try:
        own |= {a[4][0] for a in socket.getaddrinfo(socket.gethostname(), None)}
    except OSError:
        pass
    if not addrs:
        return False
    return all(ipaddress.ip_address(a.split("%")[0]).is_loopback or a in own for a in addrs)


def scheduler_security(scheduler: str, settings: Settings):
    """The ``distributed.security.Security`` to reach ``scheduler`` with, or None for a plain
    connection; ``BadInputError`` for a plain address on another machine without
    ``--trust-network`` (an open scheduler runs any code a client sends), for TLS files
    without a tls:// address, or for a tls:// address without all three files."""
    proto, sep, rest = scheduler.partition("://")
    if not sep:
        proto, rest = "tcp", scheduler
    files = {"--tls-ca": settings.tls_ca, "--tls-cert": settings.tls_cert,
             "--tls-key": settings.tls_key}
    if proto in ("tls", "wss"):
        lacking = [k for k, v in files.items() if not v]
        if lacking:
            raise BadInputError(f"--scheduler {scheduler}: a TLS scheduler needs "
                                f"{', '.join(lacking)} (or [farm] tls_ca/tls_cert/tls_key)")
        for k, v in files.items():
            if not os.path.isfile(v):
                raise BadInputError(f"option {k}: {v}: no such file")
        from distributed.security import Security
        return Security(tls_ca_file=settings.tls_ca, tls_client_cert=settings.tls_cert,
                        tls_client_key=settings.tls_key, require_encryption=True)
    if any(files.values()):
        raise BadInputError(f"--scheduler {scheduler}: --tls-ca/--tls-cert/--tls-key need a "
                            "tls:// scheduler address")
    if proto == "inproc":
        return None
    host = rest.rsplit(":", 1)[0] if ":" in rest else rest
    host = host.strip("[]")
    if not settings.trust_network and not _is_this_machine(host):
        raise BadInputError(
            f"--scheduler {scheduler}: a plain {proto}:// scheduler on another machine is "
            "unauthenticated and runs any code a client sends; use a tls:// scheduler with "
            "--tls-ca/--tls-cert/--tls-key, or pass --trust-network if this network is trusted "
            "(docs/farm.md)")
    return None


def _open_cluster(distributed, scheduler, workers, settings):
    """(client, cluster or None, device spec per worker or None)."""
    if scheduler:
        security = scheduler_security(scheduler, settings)
        try:
            client = distributed.Client(scheduler, timeout="30s", security=security)
        except (OSError, TimeoutError) as exc:
            raise DeviceError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        try:
            client.wait_for_workers(workers or 1, timeout=WORKER_WAIT_S)
        except (TimeoutError, OSError):
            n = len(client.scheduler_info().get("workers", {}))
            client.close()
            raise DeviceError(f"Dask scheduler {scheduler}: {n} worker(s) after "
                              f"{WORKER_WAIT_S:.0f} s, {workers or 1} needed") from None
        return client, None, None
    specs = _local_device_specs(settings)
    n = workers or len(specs)
    # loopback only: no other machine can reach the scheduler, a worker or a dashboard
    cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                       host=LOCAL_HOST, dashboard_address=None)
    client = distributed.Client(cluster)
    return client, cluster, specs


def _farm_settings(settings: Settings, retries, workers) -> Settings:
    """``settings`` checked for a farm run, with the shot range fixed once for every chunk."""
    settings = settings.validate()
    if not isinstance(retries, int) or retries < 0:
        raise BadInputError(f"option --retries: {retries!r} is not an integer >= 0")
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise BadInputError(f"option --workers: {workers!r} is not a positive integer")
    if settings.overwrite_input:
        raise BadInputError("quieten farm: --overwrite-input is refused: a chunk reads handle "
                            "frames that another chunk may already have replaced with denoised "
                            "ones; write to another output pattern (docs/farm.md)")
    if settings.shot_range is None:
        # every chunk must see one shot range: fixed here, once, from the frames on disk
        inp = FramePattern(settings.input)
        shot, step = shot_frames(settings, inp, inp.existing_frames())
        settings = dataclasses.replace(settings, shot_range=f"{shot[0]}-{shot[-1]}x{step}")
        log.info("farm: every chunk runs with --shot-range %s", settings.shot_range)
    return settings


def _prepare_workers(client, specs, total: int) -> list[str]:
    """The workers' addresses; on a local cluster worker i drives device i (round robin); chunk
    starts are logged as the workers announce them."""
    addresses = sorted(client.scheduler_info()["workers"])
    if specs is not None:
        for i, addr in enumerate(addresses):
            client.run(_assign_device, specs[i % len(specs)], workers=[addr])

    def started(event):
        msg = event[1] if isinstance(event, tuple) else event
        log.info("chunk %d/%d frames %s started on %s (attempt %d)", msg["index"], total,
                 msg["frames"], printable(msg["worker"]), msg["attempt"])
    try:
        client.subscribe_topic(EVENT_TOPIC, started)
    except Exception:  # older Dask: no start lines, the finish lines still come
        pass
    return addresses


def _chunk_report(fut) -> dict:
    """The chunk's report (run_chunk's), or one for a task that could not run at all."""
    try:
        return fut.result()
    except Exception as exc:  # the worker died or the task could not run at all
        return {"ok": False, "written": [], "skipped": [], "seconds": 0.0, "worker": "?",
                "device": "", "exit_code": errors.EXIT_INTERNAL, "traceback": None,
                "error": f"worker lost or task failed: {type(exc).__name__}: {exc}"}


def _record_attempt(chunk: ChunkResult, rep: dict) -> None:
    """An attempt's report into its chunk: the frames written so far over every attempt."""
    chunk.written = sorted(set(chunk.written) | set(rep["written"]))
    chunk.skipped = sorted((set(chunk.skipped) | set(rep["skipped"])) - set(chunk.written))
    for k in ("ok", "seconds", "worker", "device", "error", "exit_code", "traceback"):
        setattr(chunk, k, rep[k])


def _run_chunks(client, distributed, settings: Settings, chunks: list[ChunkResult],
                retries: int, progress) -> None:
    """Every chunk submitted, each failed one again up to ``retries`` times, as they finish."""
    total, done_frames, by_key = len(chunks), 0, {}

    def submit(chunk: ChunkResult):
        chunk.attempts += 1
        fut = client.submit(run_chunk, settings, chunk.index, chunk.spec, chunk.attempts,
                            key=f"quieten-chunk-{chunk.index}-a{chunk.attempts}-"
                                f"{uuid.uuid4().hex[:8]}", pure=False, retries=0)
        by_key[fut.key] = chunk
        return fut

    pending = distributed.as_completed([submit(c) for c in chunks])
    for fut in pending:
        chunk = by_key.pop(fut.key)
        rep = _chunk_report(fut)
        fut.release()
        _record_attempt(chunk, rep)
        if chunk.ok:
            log.info("chunk %d/%d frames %s finished in %.2f s on %s: %d written, %d skipped",
                     chunk.index, total, chunk.spec, chunk.seconds, printable(chunk.worker),
                     len(rep["written"]), len(rep["skipped"]))
            done_frames += len(chunk.frames)
            progress.update(done_frames)
        elif chunk.attempts <= retries:
            log.warning("chunk %d/%d frames %s failed in %.2f s on %s (exit %d, attempt %d "
                        "of %d): %s; retrying", chunk.index, total, chunk.spec, chunk.seconds,
                        printable(chunk.worker), chunk.exit_code, chunk.attempts, retries + 1,
                        printable(chunk.error))
            pending.add(submit(chunk))
        else:
            log.error("chunk %d/%d frames %s FAILED (exit %d) after %d attempt(s): %s",
                      chunk.index, total, chunk.spec, chunk.exit_code, chunk.attempts,
                      printable(chunk.error))
            if chunk.traceback:
                log.error("%s", chunk.traceback.rstrip())
    progress.done()


def _log_summary(result: FarmResult, total: int) -> None:
    failed = result.failed
    log.info("farm: %d of %d chunk(s) done (%d frame(s) written, %d skipped), %d failed, "
             "in %.2f s", total - len(failed), total, len(result.written), len(result.skipped),
             len(failed), result.seconds)
    for c in failed:
        log.error("failed chunk %d/%d: frames %s, exit %d: %s", c.index, total, c.spec,
                  c.exit_code, printable(c.error))


def run_farm(settings: Settings, chunk_size: int = DEFAULT_CHUNK, scheduler: str | None = None,
             workers: int | None = None, retries: int = 1, progress=None) -> FarmResult:
    """Denoise ``settings``' frames in chunks of ``chunk_size`` on a Dask cluster.

    Never raises for a failing chunk (see :class:`FarmResult`); raises ``BadInputError`` for
    bad arguments or a missing Dask, ``DeviceError`` when the cluster cannot be reached."""
    t_start = time.perf_counter()
    settings = _farm_settings(settings, retries, workers)
    frames = requested_frames(settings)
    check_output_is_not_input(settings, frames)  # exit 2 before any chunk can replace an input
    chunks = [ChunkResult(i + 1, c, frames_text(c))
              for i, c in enumerate(split_chunks(frames, chunk_size))]
    distributed = _import_distributed()
    client, cluster, specs = _open_cluster(distributed, scheduler, workers, settings)
    total = len(chunks)
    try:
        addresses = _prepare_workers(client, specs, total)
        log.info("farm: %d frame(s) in %d chunk(s) of up to %d on %d worker(s) (%s)",
                 len(frames), total, chunk_size, len(addresses),
                 scheduler or "local cluster")
        _run_chunks(client, distributed, settings, chunks, retries,
                    progress or Progress(len(frames)))
        result = FarmResult(chunks, time.perf_counter() - t_start, len(addresses))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    _log_summary(result, total)
    return result


# ------------------------------------------------------------------------------ command line
FARM_EPILOG = f"""Each chunk is one `quieten denoise --frames CHUNK` run on a Dask worker: frames beyond
a chunk's ends are read as context, so the output equals one whole-shot run. Paths must be the
same on every worker (a shared file system). See docs/farm.md.

examples:
  # one machine, one worker per OpenCL device
  quieten farm render/shot.####.exr -o out/shot.####.exr --chunk-size 10 --skip-existing
  # a cluster over TLS: `dask scheduler --protocol tls --tls-ca-file ...` on one host,
  # `dask worker tls://HOST:8786 --nthreads 1 --tls-ca-file ...` on each (docs/farm.md, Security)
  quieten farm render/shot.####.exr -o out/shot.####.exr --scheduler tls://HOST:8786 \\
      --tls-ca ca.pem --tls-cert me.pem --tls-key me.key

exit status:
  {errors.EXIT_OK}    every chunk succeeded
  {errors.EXIT_BAD_INPUT}, {errors.EXIT_DEVICE}, {errors.EXIT_IO}, {errors.EXIT_INTERNAL}  the exit status of the first failed chunk (in frame order),
             with the meanings of `quieten denoise --help`; 2 also for a bad farm option
             or Dask not installed, 3 when the scheduler or its workers cannot be reached
  {errors.EXIT_INTERRUPTED}  interrupted"""


def add_farm_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``farm`` on the CLI's subparsers: the denoise flags plus the farm's own."""
    p = subparsers.add_parser(
        "farm", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="denoise a shot in frame-range chunks on a Dask cluster",
        description="Split a shot into frame-range chunks and denoise them on a Dask "
                    "distributed cluster (pip install quieten[farm]).",
        epilog=FARM_EPILOG)
    args.add_denoise_args(p)
    g = p.add_argument_group("farm")
    g.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK, metavar="N",
                   help=f"frames per chunk (default {DEFAULT_CHUNK})")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="Dask scheduler, e.g. tls://host:8786 (default: a local cluster on "
                        "127.0.0.1)")
    g.add_argument("--workers", type=int, metavar="N",
                   help="local cluster: worker processes (default one per OpenCL device); "
                        "with --scheduler: workers to wait for (default 1)")
    g.add_argument("--retries", type=int, default=1, metavar="N",
                   help="run a failed chunk again up to N times (default 1)")
    args.add_knob_group(g, "farm")   # --tls-ca/--tls-cert/--tls-key, --trust-network
    # what each flag defaults to, so cmd_farm can tell typed flags from defaults on its own
    p.set_defaults(farm_defaults={a.dest: a.default for a in p._actions
                                  if a.dest not in ("help", "input")})
    return p


def _quiet_dask(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.WARNING or not record.name.startswith(("distributed", "tornado"))


def cmd_farm(ns: argparse.Namespace) -> int:
    """The ``farm`` subcommand: settings as for denoise (defaults < --config < flags)."""
    explicit = getattr(ns, "explicit", None)
    if explicit is None:  # main() did not compute it: flags whose value is not the default
        defaults = getattr(ns, "farm_defaults", {})
        explicit = {d for d, v in defaults.items() if getattr(ns, d, v) != v}
        if ns.input is not None:
            explicit.add("input")
    ns.explicit = explicit
    settings = args.denoise_settings(ns)  # as denoise: --config, else the recognised layout
    if not getattr(ns, "verbose", False):  # Dask's own INFO chatter would bury the chunk lines
        for handler in logging.getLogger().handlers:
            handler.addFilter(_quiet_dask)
    result = run_farm(settings, ns.chunk_size, scheduler=ns.scheduler, workers=ns.workers,
                      retries=ns.retries)
    return result.exit_code


def main(argv: list[str] | None = None) -> int:
    """``python -m quieten.farm ARGS`` = ``quieten farm ARGS`` (the CLI's own error handling)."""
    return args.run_command(["farm", *(sys.argv[1:] if argv is None else argv)], _farm_parser,
                            {"farm": cmd_farm})


def _farm_parser() -> argparse.ArgumentParser:
    """``quieten`` with its ``farm`` command only (what ``python -m quieten.farm`` parses)."""
    p = args.Parser(prog="quieten")
    add_farm_parser(p.add_subparsers(dest="command", metavar="COMMAND", parser_class=args.Parser))
    return p


if __name__ == "__main__":  # pragma: no cover - run the module's own copy, not __main__'s
    from quieten.farm import main as _main
    sys.exit(_main())
