"""Throughput benchmark: ``workflow ingest`` + ``workflow run`` as a user runs them, by size and workers.

For each size (1, 4 and 16 megapixels; ``--quick``: 0.25 and 1), a dome capture of 43 JPEG
photographs is written (a painted surface with a canvas-like relief texture and colour grain,
lit by Lambert + Blinn-Phong, with a little sensor noise, rendered one light at a time so the
bench itself stays small), then timed as two commands in subprocesses, exactly as on the
command line: ``workflow ingest`` and ``workflow run --workers N`` (N = 1 and 2, default settings;
``--model paper`` at the two smallest sizes). Then a collection of ``COLLECTION_CAPTURES`` copies
of the first size's capture (3 with ``--quick``) is ingested and fitted the same way, one command
each for all of them: a museum's many captures, which a cluster overlaps. A sampler polls
``/proc`` every 0.1 s for the run's process tree and keeps each process's peak resident set
(``VmHWM``), so the record gives the peak of the main process and of every Dask worker.

Figures are rates (pixels per second) and ratios measured in the same run: 2 workers against 1
(the fastest run of each), the paper model against the default. Writes ``DIR/throughput.json`` and
``DIR/throughput.png``.

Usage: ``python -m bench.throughput -o DIR [--quick]`` (``make bench`` runs it through ``bench.run``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

N_LIGHTS = 43
SIZES_MP = (1, 4, 16)
QUICK_SIZES_MP = (0.25, 1)
#: the collection row: this many captures of the first size, fitted by one command
COLLECTION_CAPTURES = 8
QUICK_COLLECTION_CAPTURES = 3


def _bin(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def write_collection(root: Path, megapixels: float, seed: int = 0) -> Path:
    """A ``COLLECTION/<id>/`` dome capture of 43 JPEGs at about ``megapixels`` (4:3), and its ``.lp``."""
    from PIL import Image

    from paintlight.synth import dome_directions

    W = int(round(np.sqrt(megapixels * 1e6 * 4 / 3) / 8)) * 8
    H = int(round(W * 3 / 4 / 8)) * 8
    cid = f"dome{megapixels:g}mp"
    folder = root / cid
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    # a relief of a few sinusoids plus a per-pixel canvas texture, and a colour field with grain:
    # the photographs then weigh (about 2 MB a JPEG at 4 MP) and compress (about 1.05x by zstd)
    # like real ones; a smooth field made JPEGs a tenth of the size that compressed 12x
    h = sum(rng.uniform(0.5, 1.5)
            * np.sin(2 * np.pi * (xx * rng.uniform(2, 9) / W + yy * rng.uniform(2, 9) / H + rng.uniform()))
            for _ in range(4)).astype(np.float32)
    h += rng.normal(0.0, 0.6, size=h.shape).astype(np.float32)
    gy, gx = np.gradient(h * 0.02 * W / 100.0)
    n = np.stack([-gx, -gy, np.ones_like(h)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    kd = np.stack([0.35 + 0.25 * np.sin(2 * np.pi * (xx / W * f + p))
                   for f, p in ((3, 0.1), (5, 0.4), (2, 0.7))], axis=-1).astype(np.float32)
    kd *= (1.0 + 0.15 * rng.normal(size=(H, W, 1))).astype(np.float32)
    ks = (0.15 * (np.sin(2 * np.pi * yy / H * 3) > 0)).astype(np.float32)[..., None]
    lights = dome_directions(N_LIGHTS, 75.0, 4)
    lines = [str(N_LIGHTS)]
    V = np.array([0.0, 0.0, 1.0], np.float32)
    for k, L in enumerate(lights.astype(np.float32)):
        ndl = np.clip(n @ L, 0.0, None)
        hv = (L + V) / np.linalg.norm(L + V)
        lobe = np.clip(n @ hv, 0.0, None) ** 30.0
        img = kd * ndl[..., None] + ks * lobe[..., None]
        img += rng.normal(0.0, 0.004, size=img.shape).astype(np.float32)  # sensor noise
        srgb = np.where(img <= 0.0031308, img * 12.92,
                        1.055 * np.power(np.clip(img, 0.0031308, 1), 1 / 2.4) - 0.055)
        name = f"img{k:02d}.jpg"
        Image.fromarray(np.clip(np.rint(srgb * 255), 0, 255).astype(np.uint8)).save(folder / name, quality=92)
        lines.append(f"{name} {L[0]:.6f} {L[1]:.6f} {L[2]:.6f}")
    (folder / "dome.lp").write_text("\n".join(lines) + "\n")
    return root


class TreeSampler:
    """Peak ``VmHWM`` (bytes) of a process and all its descendants, polled from ``/proc``.

    ``VmHWM`` is a process's own high-water mark, so a poll only has to come before the process
    exits. The known processes are polled every ``period``; the search for new descendants, which
    reads every process's ``stat`` (2-3 ms of a core for 70 processes), every ``scan_period``: at
    every 0.1 s the sampler took 3 % of a core, which a run on two busy workers pays in its time.
    """

    def __init__(self, pid: int, period: float = 0.1, scan_period: float = 0.5):
        self.pid, self.period, self.scan_period = pid, period, scan_period
        self.peaks: dict[int, tuple[str, int]] = {}
        self._kinds: dict[int, str] = {pid: "main"}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def _children(self) -> dict[int, int]:
        parent = {}
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    with open(f"/proc/{d}/stat") as f:
                        parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
                except (OSError, ValueError, IndexError):
                    pass
        return parent

    def _discover(self) -> None:
        """Add the descendants not yet known, with their kind (from their command line, read once)."""
        parent = self._children()
        grew = True
        while grew:
            grew = False
            for p, pp in parent.items():
                if pp in self._kinds and p not in self._kinds:
                    try:
                        with open(f"/proc/{p}/cmdline", "rb") as f:
                            cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
                    except OSError:
                        continue
                    self._kinds[p] = "worker" if "spawn" in cmd or "multiprocessing" in cmd else "child"
                    grew = True

    def _loop(self):
        next_scan = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_scan:
                self._discover()
                next_scan = time.monotonic() + self.scan_period
            for p, kind in list(self._kinds.items()):
                try:
                    with open(f"/proc/{p}/status") as f:
                        hwm = next((int(line.split()[1]) * 1024 for line in f
                                    if line.startswith("VmHWM:")), 0)
                except (OSError, ValueError):
                    continue
                old = self.peaks.get(p, (kind, 0))
                self.peaks[p] = (kind, max(old[1], hwm))
            self._stop.wait(self.period)

    def summary(self) -> dict:
        main = max((v for k, v in self.peaks.values() if k == "main"), default=0)
        workers = sorted((v for k, v in self.peaks.values() if k != "main"), reverse=True)
        return {"main_peak_mb": main / 2**20, "worker_peaks_mb": [w / 2**20 for w in workers]}


def timed(cmd: list[str], env: dict) -> dict:
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)
    with TreeSampler(proc.pid) as sampler:
        out, err = proc.communicate()
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {err.strip()[-500:]}")
    return {"seconds": seconds, "stdout": out, **sampler.summary()}


def capture_tile(folder: Path, size: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tile's worth of a :func:`write_collection` capture, as the paper fit gets it: ``(stack
    (P, K, 3) float32 linear, saturated (P, K, 3), lights (K, 3))``, decoded from its JPEGs by the
    pipeline's rule (``workflow.stages.decode_raw``, sRGB, clip at 255).

    ``size`` rows spread over the image's height, ``size`` columns at its centre: the scene's
    specular bands run across the image, and a tile of it fits 1.8x faster or slower than
    another (a tile in the middle of a band, 9 us a pixel; one across bands, 16 us)."""
    from PIL import Image

    from workflow.stages import decode_raw

    lines = (folder / "dome.lp").read_text().split("\n")[1:]
    entries = [ln.split() for ln in lines if ln.strip()]
    raws = []
    for name, *_ in entries:
        with Image.open(folder / name) as im:
            W, H = im.size
            c0 = (W - size) // 2
            strip = np.asarray(im.crop((c0, 0, c0 + size, H)).convert("RGB"))
            raws.append(strip[np.linspace(0, H - 1, size).astype(int)])
    raw = np.ascontiguousarray(np.stack(raws, axis=2).reshape(size * size, len(raws), 3))
    stack, saturated = decode_raw(raw, 255.0, "srgb")
    lights = np.array([[float(v) for v in e[1:4]] for e in entries])
    return stack, saturated, lights


@contextmanager
def numba_threads(n: int):
    """numba's pool limited to ``n`` threads inside the block (nothing without numba: the numpy
    engine's only pool is BLAS)."""
    try:
        import numba
    except ImportError:
        yield
        return
    threads = numba.get_num_threads()
    numba.set_num_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(threads)


def kernel_rates(repeats: int = 3, tile=None) -> dict:
    """Single-thread rates (pixels/s) of the per-tile work, in this process, on one 256 x 256 tile.

    ``default``: the light-basis family's two passes over a pixel (its statistics, then its
    encoding); ``paper``: the paper model's fit of the same tile (``PAPER_FIT_PIXELS`` of it), the
    nonlinear kernel. Ratios of the two are measured in the same run. That tile is Lambertian
    (a few LM steps a pixel), so ``paper_capture_px_per_s`` is the same fit on ``tile``
    (:func:`capture_tile` of the end-to-end benchmark's capture, given): a lobe on part of it,
    noise, 8-bit values, as the end-to-end runs fit. ``paper_capture_all_threads_px_per_s``:
    that fit on numba's threads (``kernel_threads`` of them, the machine's cores by default).

    Single-thread means numba's pool too: the paper kernel is a parallel loop, and the records
    before this one took its "single-thread" rates on numba's two threads (84,600 px/s on the
    capture tile where one thread gave 44,000, measured in turn).
    """
    from threadpoolctl import threadpool_limits

    try:
        import numba
    except ImportError:  # the numpy engine: BLAS is its only pool
        numba = None
    threads = numba.get_num_threads() if numba is not None else 1

    from paintlight import lightbasis as lb
    from paintlight.models import get_model
    from paintlight.residual import PCAState
    from paintlight.synth import dome_directions

    rng = np.random.default_rng(0)
    L = dome_directions(N_LIGHTS, 75.0, 4)
    N = rng.normal(size=(65536, 3)) * [0.3, 0.3, 0] + [0, 0, 1]
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    lin = (rng.uniform(0.1, 0.8, (65536, 1, 3)) * np.clip(N @ L.T, 0, None)[..., None]).astype(np.float32)
    disp = np.clip(lin, 0, 1) ** (1 / 2.2)
    X = disp.reshape(65536, -1).astype(np.float32)
    with threadpool_limits(limits=1, user_api="blas"), numba_threads(1):
        mean, cov = lb.moments(PCAState.empty(X.shape[1]).update(X))
        rep, enc = lb.build("lightpca", mean, cov, L, 3, basis=lb.LightBasis("hsh", order=6), ridge=1e-3,
                            n_planes=16)
        t = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            PCAState.empty(X.shape[1]).update(X)
            enc.encode(X)
            t.append(time.perf_counter() - t0)
        default = 65536 / min(t)
        model = get_model("auto", rig="dome")
        sub = lin[:PAPER_FIT_PIXELS]
        model.fit(sub[:64], L)  # compiled before timing
        t0 = time.perf_counter()
        model.fit(sub, L)
        paper = len(sub) / (time.perf_counter() - t0)
        rates = {"default_px_per_s": default, "paper_px_per_s": paper, "default_vs_paper": default / paper}
        if tile is not None:
            stack, saturated, lights = tile
            from workflow.stages import PEAK_MARGIN

            # what ``workflow run --model paper`` fits (``workflow.stages.get_model``)
            paper_model = get_model("auto", rig="dome", peak_margin=PEAK_MARGIN)
            paper_model.fit(stack[:64], lights, saturated=saturated[:64])

            def capture_rate() -> float:
                best = np.inf
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    paper_model.fit(stack, lights, saturated=saturated)
                    best = min(best, time.perf_counter() - t0)
                return len(stack) / best

            rates["paper_capture_px_per_s"] = capture_rate()
    if tile is not None:
        with threadpool_limits(limits=1, user_api="blas"):
            rates["paper_capture_all_threads_px_per_s"] = capture_rate()
        rates["kernel_threads"] = threads
    return rates


PAPER_FIT_PIXELS = 16384


def _gram_loop(_=None) -> float:
    """Seconds for a fixed single-thread numpy workload (tile-sized Gram products)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        X = np.random.default_rng(0).random((65536, 129), dtype=np.float32)
        t0 = time.perf_counter()
        for _ in range(20):
            X.T @ X
            X * np.float32(2.0)
        return time.perf_counter() - t0


def parallel_ceiling(repeats: int = 3) -> tuple[float, float]:
    """How much faster two processes get through two copies of a workload than one process (<= 2),
    and the one process's fastest time for it (seconds).

    The machine is shared: when other jobs hold a core, a second worker cannot give 2x, and the
    pipeline's worker ratio is only meaningful against this ceiling measured in the same run.
    One process and two are timed in turn ``repeats`` times and the fastest of each kept: a single
    pair of timings gave 2.2-2.8 ("one" slowed by a neighbour's burst), which no machine can.
    The single-process time is a measure of the host's speed in that run with none of this
    project's code in it (the same code's rates differed 2x between records made in different
    spells of the host). It measures BLAS arithmetic only: it moved 0.84-0.97 s while the
    pipeline's rates moved 1.35x, so it does not follow every slowdown.
    """
    import multiprocessing

    ones, twos = [], []
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        pool.map(_gram_loop, [0, 1])  # started and warm: the timed maps are the work alone
        for _ in range(repeats):
            ones.append(_gram_loop())
            t0 = time.perf_counter()
            pool.map(_gram_loop, [0, 1])
            twos.append(time.perf_counter() - t0)
    return 2 * min(ones) / min(twos), min(ones)


def collection_of(coll: Path, copies: int, root: Path) -> Path:
    """A collection of ``copies`` captures, each a copy of ``coll``'s one capture under its own id."""
    (src,) = list(coll.iterdir())
    for i in range(copies):
        shutil.copytree(src, root / f"{src.name}-{i + 1}")
    return root


def _measure(tmp: Path, coll: Path, mp: float, model: str, workers: int, env: dict) -> dict:
    """One ``workflow ingest`` + ``workflow run --workers N`` of a fresh home: the record's row.

    ``coll`` may hold several captures (the collection row): the row then counts all their
    pixels, ``megapixels`` is that total and ``captures`` their number.
    """
    home = tmp / f"home-{mp:g}-{model}-{workers}"
    ing = timed([_bin("workflow"), "ingest", str(coll), "--home", str(home)], env)
    res = timed([_bin("workflow"), "run", "--home", str(home), "--workers", str(workers), "--json",
                 "--model", model], env)
    caps = json.loads(res["stdout"])["captures"]
    rec = caps[0]
    pixels = sum(c["pixels"] for c in caps)
    shutil.rmtree(home, ignore_errors=True)
    return {
        "megapixels": pixels / 1e6, "model": model, "workers": workers, "lights": N_LIGHTS,
        "captures": len(caps),
        "ingest_seconds": ing["seconds"], "run_seconds": res["seconds"],
        "ingest_and_run_px_per_s": pixels / (ing["seconds"] + res["seconds"]),
        "run_px_per_s": pixels / res["seconds"],
        "main_peak_mb": res["main_peak_mb"], "worker_peaks_mb": res["worker_peaks_mb"],
        "ingest_peak_mb": ing["main_peak_mb"],
        "heldout_rms": rec.get("heldout_rms"), "bytes_per_pixel": rec.get("bytes_per_pixel"),
    }


def _fastest_rows(tmp: Path, coll: Path, mp: float, model: str, env: dict, repeats: int) -> list[dict]:
    """The 1- and 2-worker rows of ``coll`` with ``model``: the fastest of ``repeats`` each."""
    tries = {1: [], 2: []}
    # the repetitions alternate 1 and 2 workers, so both meet the same spells of the shared
    # machine; the fastest repetition of each is kept, every one recorded
    for _ in range(repeats):
        for workers in (1, 2):
            tries[workers].append(_measure(tmp, coll, mp, model, workers, env))
    rows = []
    for workers in (1, 2):
        row = min(tries[workers], key=lambda r: r["ingest_seconds"] + r["run_seconds"])
        row["repetitions"] = [[r["ingest_seconds"], r["run_seconds"]] for r in tries[workers]]
        rows.append(row)
        rate = row["ingest_and_run_px_per_s"]
        what = f"{row['captures']} x {mp / row['captures']:g} MP" if row["captures"] > 1 else f"{mp:g} MP"
        print(f"throughput: {what} {model} x{workers}: ingest {row['ingest_seconds']:.1f} s, "
              f"run {row['run_seconds']:.1f} s, {rate:,.0f} px/s end to end "
              f"(fastest of {len(tries[workers])})", file=sys.stderr, flush=True)
    return rows


def run(out: Path, quick: bool = False, models: tuple[str, ...] = ("auto", "paper"),
        repeats: int = 2) -> dict:
    """Time ingest + run at every size; ``models``: the default (``auto``) and/or ``paper``.

    Each model is timed ``repeats`` times per worker count, the fastest kept (the shared machine
    only ever slows a command down: ingest's system time varied 30x at identical page faults, and
    within one record the same 4 MP ingest took 1.8 s and 4.0 s); every repetition is recorded.

    A run of one model replaces that model's rows of an existing ``throughput.json`` in ``out``
    and keeps the other's (so either can be measured again alone).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sizes = QUICK_SIZES_MP if quick else SIZES_MP
    load_before = os.getloadavg()
    ceiling_before, reference_before = parallel_ceiling()
    env = {k: v for k, v in os.environ.items() if k != "PAINTLIGHT_HOME"}
    rows = []
    tile = None
    with tempfile.TemporaryDirectory(prefix="paintlight-throughput-") as tmp:
        tmp = Path(tmp)
        for mp in sizes:
            coll = write_collection(tmp / f"coll{mp:g}", mp)
            (cid,) = [p.name for p in coll.iterdir()]
            if tile is None:
                tile = capture_tile(coll / cid)
            todo = [m for m in models if m == "auto" or (m == "paper" and mp in sizes[:2])]
            for model in todo:
                rows += _fastest_rows(tmp, coll, mp, model, env, repeats)
            if mp == sizes[0] and "auto" in models:
                # a collection of captures of this size: one command fits them all, and on a
                # cluster it overlaps them (the next capture's fit while this one is finished)
                n = QUICK_COLLECTION_CAPTURES if quick else COLLECTION_CAPTURES
                many = collection_of(coll, n, tmp / f"collection{mp:g}")
                rows += _fastest_rows(tmp, many, mp * n, "auto", env, repeats)
                shutil.rmtree(many)
    kept = []
    if set(models) != {"auto", "paper"} and (out / "throughput.json").exists():
        previous = json.loads((out / "throughput.json").read_text())["rows"]
        kept = [r for r in previous if r["model"] not in models]
    rows = kept + rows
    ratios = {}
    single = [r for r in rows if r.get("captures", 1) == 1]
    many = {r["workers"]: r for r in rows if r.get("captures", 1) > 1}
    if set(many) == {1, 2}:
        fastest = {w: min(rep[1] for rep in many[w]["repetitions"]) for w in (1, 2)}
        ratios["collection_two_workers_vs_one"] = fastest[1] / fastest[2]
        ratios["collection_two_workers_vs_one_end_to_end"] = (many[2]["ingest_and_run_px_per_s"]
                                                              / many[1]["ingest_and_run_px_per_s"])
        # the collection's run rate on 2 workers against one capture's of the same size
        one = {r["workers"]: r for r in single
               if r["model"] == "auto" and abs(r["megapixels"] - sizes[0]) / sizes[0] < 0.05}
        if 2 in one:
            ratios["collection_vs_one_capture_run_rate_two_workers"] = (many[2]["run_px_per_s"]
                                                                       / one[2]["run_px_per_s"])
    for mp in sizes:
        sel = {(r["model"], r["workers"]): r for r in single if abs(r["megapixels"] - mp) / mp < 0.05}
        if ("auto", 1) in sel and ("auto", 2) in sel:
            # the run times' ratio is of each worker count's fastest run, whichever repetition's
            # ingest was fastest (the row's); the end-to-end ratio is of the rows
            fastest = {w: min(rep[1] for rep in sel[("auto", w)].get("repetitions")
                              or [[None, sel[("auto", w)]["run_seconds"]]]) for w in (1, 2)}
            ratios[f"{mp:g}MP_two_workers_vs_one"] = fastest[1] / fastest[2]
            e2e = {w: sel[("auto", w)]["ingest_and_run_px_per_s"] for w in (1, 2)}
            ratios[f"{mp:g}MP_two_workers_vs_one_end_to_end"] = e2e[2] / e2e[1]
        if ("paper", 2) in sel and ("auto", 2) in sel:
            ratios[f"{mp:g}MP_paper_vs_default_rate"] = (sel[("paper", 2)]["run_px_per_s"]
                                                        / sel[("auto", 2)]["run_px_per_s"])
    from workflow.evaluate_report import machine_info

    # the CPU and the library versions too: records of different stops were made on different
    # hosts (an Intel Xeon, then an AMD EPYC, where the paper model's kernel ran 26 % slower)
    kernel = kernel_rates(tile=tile)
    for mp in sizes:
        sel = {(r["model"], r["workers"]): r for r in single if abs(r["megapixels"] - mp) / mp < 0.05}
        if ("paper", 2) in sel and "paper_capture_px_per_s" in kernel:
            # the pipeline on 2 workers against one thread of its kernel, both in this run, so
            # that the host's speed in the run cancels (the kernel's tile is of the first size's
            # capture: against another size's, the pixels' cost differs too)
            ratios[f"{mp:g}MP_paper_end_to_end_vs_kernel_thread"] = (
                sel[("paper", 2)]["ingest_and_run_px_per_s"] / kernel["paper_capture_px_per_s"])
    ceiling_after, reference_after = parallel_ceiling()
    result = {"rows": rows, "ratios": ratios, "kernel": kernel,
              "machine": {**machine_info(), "load_average_before": load_before,
                          "load_average": os.getloadavg(),
                          "two_process_ceiling_before": ceiling_before,
                          "two_process_ceiling_after": ceiling_after,
                          "reference_seconds_before": reference_before,
                          "reference_seconds_after": reference_after}}
    (out / "throughput.json").write_text(json.dumps(result, indent=2))
    _chart(rows, out / "throughput.png")
    return result


def _chart(rows, path: Path) -> None:
    from bench.charts import save_figure, two_panels

    fig, (a, b) = two_panels((10, 3.8))
    for model in dict.fromkeys(r["model"] for r in rows):
        for workers in (1, 2):
            rs = sorted((r for r in rows if r["model"] == model and r["workers"] == workers
                         and r.get("captures", 1) == 1), key=lambda r: r["megapixels"])
            if not rs:
                continue
            x = [r["megapixels"] for r in rs]
            style = "-o" if workers == 2 else "--s"
            label = f"{'default' if model == 'auto' else model}, {workers} worker{'s' * (workers > 1)}"
            a.plot(x, [r["ingest_and_run_px_per_s"] / 1e3 for r in rs], style, label=label)
            b.plot(x, [max(r["worker_peaks_mb"] or [r["main_peak_mb"]]) for r in rs], style, label=label)
    for r in (r for r in rows if r.get("captures", 1) > 1):
        a.plot([r["megapixels"]], [r["ingest_and_run_px_per_s"] / 1e3], "*" if r["workers"] == 2 else "x",
               markersize=10, label=f"{r['captures']} captures of {r['megapixels'] / r['captures']:.2g} MP, "
                                    f"{r['workers']} worker{'s' * (r['workers'] > 1)}")
    a.set(xscale="log", xlabel="megapixels (43 lights; a collection: all its captures')",
          ylabel="ingest + run, thousand px/s", title="throughput")
    b.set(xscale="log", xlabel="megapixels (43 lights)", ylabel="peak RSS of the largest worker (MB)",
          title="memory")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    save_figure(fig, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", default="bench-results")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--models", nargs="+", choices=["auto", "paper"], default=["auto", "paper"],
                        help="one model alone replaces its rows of an existing record")
    parser.add_argument("--repeats", type=int, default=2, help="repetitions of each row (fastest kept)")
    args = parser.parse_args(argv)
    run(Path(args.out), quick=args.quick, models=tuple(args.models), repeats=max(1, args.repeats))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
