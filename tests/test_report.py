"""``quieten report``: the numbers the page shows, the page in a real browser, bad input.

What is asserted and why:
* the per-pair flicker and temporal change and the per-frame relMSE in the page (its embedded
  JSON and its table) equal quieten.metrics called here on the synthetic shot's own arrays and
  vectors (to 1e-9 relative: the same float64 functions on the same float32 data), for a shot
  with forward vectors only (warped t -> t-1 along F_{t-1}) and for one with Blender's 4-channel
  vectors (t-1 -> t along B_t); and the denoised sequence changes less than the noisy one on
  every pair (what the denoiser is for; by a factor > 2 on these shots);
* headless Chromium (Debian's ``chromium``; skipped with the reason when absent) opens the
  page: every <img> has loaded (naturalWidth > 0) and is not one flat colour, the page logs no
  console error, and a screenshot is taken and is not blank;
* the figures have no overlapping text (quieten.plots.overlapping_texts, itself checked to find
  an overlap it is shown), also the frontier plot of scripts/frontier.py on clustered points;
* bad input is exit 2 with one line naming what is wrong and no page written (frames, size,
  pass, all reference frames missing, matplotlib missing); a missing reference frame gives a
  page that says which; a failing write leaves the previous page and no temp file.
Shots are 40x24, 4-5 frames: the module's denoise runs take a few seconds on PoCL.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from quieten import exr, metrics, synthetic  # noqa: E402
from quieten.cli import main  # noqa: E402
from quieten.frames import FramePattern  # noqa: E402
from quieten.shot.run import denoise  # noqa: E402
from quieten.settings import Settings  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
W, H = 40, 24


def _make(tmp, layout, frames=5, seed=3):
    shot = synthetic.make_shot(W, H, frames, camera="pan", spp=4, seed=seed)
    paths = shot.write(tmp / "in", "s.####.exr", layout=layout)
    return shot, paths


@pytest.fixture(scope="module")
def simple(tmp_path_factory, device):
    tmp = tmp_path_factory.mktemp("report_simple")
    shot, paths = _make(tmp, "simple")
    out = tmp / "den" / "s.####.exr"
    denoise(Settings(record_timing=True, input=str(paths["noisy"]), output=str(out), ident="Pref", motion="motion",
                     confidence_aov=True), device)
    return shot, paths, out, tmp


@pytest.fixture(scope="module")
def cycles(tmp_path_factory, device):
    tmp = tmp_path_factory.mktemp("report_cycles")
    shot, paths = _make(tmp, "cycles", frames=4, seed=5)
    out = tmp / "den" / "s.####.exr"
    # no layout flags: denoise recognises the Cycles layout (Combined, Pref, Vector, cycles)
    assert main(["denoise", str(paths["noisy"]), "-o", str(out), "--record-timing"]) == 0
    rec = exr.recorded_attribute(FramePattern(out).path(1))["settings"]
    assert (rec["passes"], rec["ident"], rec["motion"], rec["motion_convention"]) == (
        ["ViewLayer.Combined"], "ViewLayer.Pref", "ViewLayer.Vector", "cycles")
    return shot, paths, out, tmp


def page_data(page: Path) -> dict:
    text = page.read_text()
    m = re.search(r"<script type='application/json' id='quieten-report-data'>(.*?)</script>",
                  text, re.S)
    assert m, "no data block in the page"
    return json.loads(m.group(1).replace("<\\/", "</"))


def _report(args, capsys=None):
    rc = main(["report"] + [str(a) for a in args])
    return rc


def _read(pattern, frame, layer=""):
    return exr.read_exr(FramePattern(pattern).path(frame)).get_pass(layer)[:3]


# ----------------------------------------------------------------------------- numbers
def test_numbers_match_metrics_forward_vectors(simple, tmp_path, capsys):
    shot, paths, out, _ = simple
    page = tmp_path / "r.html"
    assert _report([paths["noisy"], "-d", out, "-o", page, "--reference", paths["reference"]]) == 0
    assert capsys.readouterr().out.strip() == str(page)
    data = page_data(page)
    frames = list(range(1, shot.frames + 1))
    assert data["frames"] == frames and data["motion"] == {"layer": "motion",
                                                          "convention": "forward"}
    text = page.read_text()
    den = [_read(out, f).astype(np.float64) for f in frames]
    ref = [shot.clean[i] for i in range(shot.frames)]
    for i, row in enumerate(data["per_frame"]):
        assert row["relmse_noisy"] == pytest.approx(metrics.relmse(shot.noisy[i], ref[i]), rel=1e-9)
        assert row["relmse_denoised"] == pytest.approx(metrics.relmse(den[i], ref[i]), rel=1e-9)
        assert row["denoise_seconds"] > 0 and row["window_frames"] == min(i, 2) + 1 + min(
            shot.frames - 1 - i, 2)
        assert f"{row['relmse_denoised']:.4g}" in text
    assert len(data["pairs"]) == shot.frames - 1
    for p in data["pairs"]:
        a, b = p["from"] - 1, p["to"] - 1
        assert p["motion"] == "forward"
        # forward vectors only: frame t is warped onto t-1 along F_{t-1}
        fwd = shot.forward[a]
        exp_fl = metrics.flicker_pair(den[b], den[a], ref[b], ref[a], fwd)
        exp_fl_noisy = metrics.flicker_pair(shot.noisy[b], shot.noisy[a], ref[b], ref[a], fwd)
        exp_ch = metrics.temporal_change_pair(den[b], den[a], fwd, None, ref[b], ref[a])
        exp_ch_noisy = metrics.temporal_change_pair(shot.noisy[b], shot.noisy[a], fwd, None,
                                                    ref[b], ref[a])
        assert p["flicker_denoised"] == pytest.approx(exp_fl, rel=1e-9)
        assert p["flicker_noisy"] == pytest.approx(exp_fl_noisy, rel=1e-9)
        assert p["change_denoised"] == pytest.approx(exp_ch, rel=1e-9)
        assert p["change_noisy"] == pytest.approx(exp_ch_noisy, rel=1e-9)
        assert p["flicker_denoised"] * 2 < p["flicker_noisy"]
        assert p["change_denoised"] * 2 < p["change_noisy"]
        assert f"{p['flicker_denoised']:.4g}" in text and f"{p['change_noisy']:.4g}" in text


def test_numbers_match_metrics_backward_vectors(cycles, tmp_path):
    """Blender's Vector pass has backward vectors: frame t-1 onto t along B_t; exactly-zero
    vectors count as unknown (the cycles convention's default, as the denoiser read them)."""
    shot, paths, out, _ = cycles
    page = tmp_path / "r.html"
    assert _report([paths["noisy"], "-d", out, "-o", page, "--pass", "ViewLayer.Combined",
                    "--reference", paths["reference"]]) == 0
    data = page_data(page)
    assert data["motion"]["convention"] == "cycles"
    den = [_read(out, f, "ViewLayer.Combined").astype(np.float64) for f in data["frames"]]
    ref = shot.clean
    for p in data["pairs"]:
        a, b = p["from"] - 1, p["to"] - 1
        assert p["motion"] == "backward"
        layer = exr.read_exr(FramePattern(paths["noisy"]).path(p["to"])).get_pass("ViewLayer.Vector")
        known = ~(layer == 0).all(axis=0)
        exp = metrics.flicker_pair(den[a], den[b], ref[a], ref[b], shot.backward[b], known)
        assert p["flicker_denoised"] == pytest.approx(exp, rel=1e-9)
        exp = metrics.temporal_change_pair(shot.noisy[a], shot.noisy[b], shot.backward[b], known,
                                           ref[a], ref[b])
        assert p["change_noisy"] == pytest.approx(exp, rel=1e-9)
        assert p["change_denoised"] * 2 < p["change_noisy"]
    # denoised without --confidence-aov: the page says so instead of showing a map
    assert any("--confidence-aov" in n for n in data["notes"])
    assert data["crops"]["confidence"] == [] and len(data["crops"]["change"]) == 2


def test_report_recognises_the_render_as_denoise_did(cycles, tmp_path, caplog):
    """A Cycles render denoised with no flags: the report with no flags finds the same pass
    (the auto: line of quieten.recognition, as denoise logs it) and the recorded motion; --pass
    overrides, and --no-auto falls back to the default layer (which this render lacks)."""
    import logging
    shot, paths, out, _ = cycles
    page = tmp_path / "r.html"
    with caplog.at_level(logging.INFO, logger="quieten"):
        assert _report([paths["noisy"], "-d", out, "-o", page]) == 0
    data = page_data(page)
    assert data["pass"] == "ViewLayer.Combined" and data["motion"] == {
        "layer": "ViewLayer.Vector", "convention": "cycles"}
    assert "auto: pass 'ViewLayer.Combined', the beauty of the layout of Blender Cycles" in caplog.text
    assert "motion 'ViewLayer.Vector', convention cycles: what the denoised frames' settings " \
           "record" in caplog.text
    assert "auto: identifier" not in caplog.text  # the report uses none
    assert _report([paths["noisy"], "-d", out, "-o", page, "--pass", "ViewLayer.Combined"]) == 0
    assert page_data(page)["pass"] == "ViewLayer.Combined"
    assert _report([paths["noisy"], "-d", out, "-o", tmp_path / "x.html", "--no-auto"]) == 2


def test_without_reference_change_is_normalised_by_the_denoised_frames(simple, tmp_path):
    shot, paths, out, _ = simple
    page = tmp_path / "r.html"
    assert _report([paths["noisy"], "-d", out, "-o", page, "--frames", "2-4"]) == 0
    data = page_data(page)
    assert data["frames"] == [2, 3, 4] and [p["to"] for p in data["pairs"]] == [3, 4]
    p = data["pairs"][0]
    d2, d3 = _read(out, 2), _read(out, 3)
    assert p["change_normaliser"] == "denoised" and p["flicker_denoised"] is None
    exp = metrics.temporal_change_pair(d3, d2, shot.forward[1], None, d3, d2)
    assert p["change_denoised"] == pytest.approx(exp, rel=1e-9)
    assert all(r["relmse_denoised"] is None for r in data["per_frame"])


def test_temporal_change_pair_definition():
    """temporal_change_pair is flicker_pair against a reference that does not change; zero for
    an image moved exactly along its vectors; scale-free."""
    rng = np.random.default_rng(1)
    a, b = rng.random((3, 9, 11)), rng.random((3, 9, 11))
    vec = rng.normal(size=(2, 9, 11))
    c = np.full_like(a, 0.4)
    assert metrics.temporal_change_pair(a, b, vec, None, c, c) == pytest.approx(
        metrics.flicker_pair(a, b, c, c, vec), rel=1e-12)
    moved = np.roll(a, 2, axis=2)  # pixel x of `moved` came from x - 2 in `a`
    back = np.zeros((2, 9, 11))
    back[0] = -2.0
    assert metrics.temporal_change_pair(a, moved, back) == 0.0
    assert metrics.temporal_change_pair(a, b) == pytest.approx(
        metrics.temporal_change_pair(10 * a, 10 * b, eps=metrics.EPS * 100), rel=1e-12)
    assert np.isnan(metrics.temporal_change_pair(a, b, valid=np.zeros((9, 11))))


# ----------------------------------------------------------------------------- the browser
def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no chromium on PATH (Debian: apt-get install chromium; scripts/bootstrap.sh "
                "installs it when run as root)")


PROBE = """<script>
window.__errors = [];
window.addEventListener('error', e => window.__errors.push('error: ' + (e.message || e.target && e.target.src || '?').slice(0, 80)), true);
const origError = console.error;
console.error = function(...a) { window.__errors.push('console.error: ' + a.join(' ')); origError.apply(console, a); };
async function frames(img) {  // every frame of an animated image, as the browser decodes it
  const dec = new ImageDecoder({data: await (await fetch(img.src)).arrayBuffer(), type: 'image/png'});
  await dec.tracks.ready;
  const track = dec.tracks.selectedTrack, out = [];
  for (let i = 0; i < track.frameCount; i++) {
    const r = await dec.decode({frameIndex: i});
    const c = new OffscreenCanvas(r.image.displayWidth, r.image.displayHeight);
    c.getContext('2d').drawImage(r.image, 0, 0);
    out.push(Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data));
    r.image.close();
  }
  return {animated: track.animated, count: track.frameCount, pixels: out};
}
window.__probe = new Promise(resolve => window.addEventListener('load', async () => {
  const out = [];
  for (const img of document.images) {
    let flat = null;
    if (img.complete && img.naturalWidth > 0) {
      const c = document.createElement('canvas');
      c.width = img.naturalWidth; c.height = img.naturalHeight;
      const g = c.getContext('2d');
      g.drawImage(img, 0, 0);
      const d = g.getImageData(0, 0, c.width, c.height).data;
      flat = true;
      for (let i = 4; i < d.length; i += 4) {
        if (d[i] !== d[0] || d[i + 1] !== d[1] || d[i + 2] !== d[2]) { flat = false; break; }
      }
    }
    const rec = {alt: img.alt, complete: img.complete, w: img.naturalWidth, h: img.naturalHeight, flat: flat};
    if (img.alt.startsWith('flipbook')) {
      try {
        const f = await frames(img);
        // per panel (noisy, denoised, reference; 4 white pixels apart): does any frame differ from the first
        const w = img.naturalWidth, pw = Math.round((w + 4) / img.dataset.panels) - 4;
        rec.animated = f.animated; rec.count = f.count; rec.changed = [];
        for (let k = 0; k < img.dataset.panels; k++) {
          let changed = false;
          for (let i = 1; i < f.count && !changed; i++) {
            for (let y = 0; y < img.naturalHeight && !changed; y++) {
              for (let x = k * (pw + 4); x < k * (pw + 4) + pw; x++) {
                const o = 4 * (y * w + x);
                if (f.pixels[i][o] !== f.pixels[0][o] || f.pixels[i][o + 1] !== f.pixels[0][o + 1]) { changed = true; break; }
              }
            }
          }
          rec.changed.push(changed);
        }
      } catch (e) { window.__errors.push('decode: ' + e); }
    }
    out.push(rec);
  }
  resolve({images: out, errors: window.__errors});
}));
</script>"""


def cdp_probe(browser, url: str, profile: Path, timeout: float = 120.0):
    """Open ``url`` in headless Chromium and return (the value of the page's ``window.__probe``
    promise, the browser's stderr), over the DevTools protocol on a pipe (fds 3 and 4): in real
    time, so that the image decoder's work finishes (--dump-dom's virtual time does not wait
    for it)."""
    import fcntl
    to_r, to_w = os.pipe()
    from_r, from_w = os.pipe()
    moved = []
    for fd in (to_r, from_w):  # above 4: bash's redirections to 3 and 4 cannot clobber them
        moved.append(fcntl.fcntl(fd, fcntl.F_DUPFD, 5))
        os.close(fd)
    to_r, from_w = moved
    proc = subprocess.Popen(
        ["bash", "-c", f'exec "$0" "$@" 3<&{to_r} 4>&{from_w}', browser, "--headless",
         "--no-sandbox", "--disable-gpu", "--no-first-run", f"--user-data-dir={profile}",
         "--remote-debugging-pipe", "--enable-logging=stderr", "--v=0", "about:blank"],
        pass_fds=(to_r, from_w), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    os.close(to_r)
    os.close(from_w)
    buf, ids, deadline = b"", [0], time.monotonic() + timeout

    def call(method, params=None, session=None):
        nonlocal buf
        ids[0] += 1
        msg = {"id": ids[0], "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(to_w, json.dumps(msg).encode() + b"\0")
        while time.monotonic() < deadline:
            while b"\0" not in buf:
                chunk = os.read(from_r, 1 << 20)
                assert chunk, "the browser closed the DevTools pipe"
                buf += chunk
            line, buf = buf.split(b"\0", 1)
            reply = json.loads(line)
            if reply.get("id") == ids[0]:
                return reply
        raise TimeoutError(method)

    try:
        target = call("Target.createTarget", {"url": "about:blank"})["result"]["targetId"]
        session = call("Target.attachToTarget", {"targetId": target,
                                                 "flatten": True})["result"]["sessionId"]
        call("Page.navigate", {"url": url}, session)
        while True:  # until the probe's promise exists (an evaluation in about:blank may be cut)
            reply = call("Runtime.evaluate", {"expression": "window.__probe", "awaitPromise": True,
                                              "returnByValue": True}, session)
            value = reply.get("result", {}).get("result", {}).get("value")
            if value is not None:
                break
            time.sleep(0.1)
        call("Browser.close")
    finally:
        os.close(to_w)
        os.close(from_r)
        err = proc.communicate(timeout=timeout)[1]
    return value, err


@pytest.mark.parametrize("variant", ["full", "bare"])
def test_page_in_headless_chromium(simple, cycles, tmp_path, variant):
    """full: reference and confidence, 5 frames; bare: two frames of the Cycles shot denoised
    and reviewed with no flags, no reference, no confidence channel (no confidence plot: the
    page says why instead of showing an empty picture). Each flipbook, decoded by the browser
    itself (ImageDecoder), is animated and every one of its panels changes over its frames."""
    browser = _chromium()
    page = tmp_path / "r.html"
    if variant == "full":
        shot, paths, out, _ = simple
        args = ["--reference", paths["reference"]]
        per_crop, n_img = 5, 3 * 3 + 2  # noisy, denoised, reference, confidence, flipbook; sheet, 2 figures
    else:
        shot, paths, out, _ = cycles
        args = ["--frames", "2-3"]  # the pass recognised as denoise recognised it
        per_crop, n_img = 3, 2 * 2 + 1  # noisy, denoised, flipbook; the sheet, the change plot
    assert _report([paths["noisy"], "-d", out, "-o", page] + args) == 0
    crops = page_data(page)["crops"]
    n_img += per_crop * (len(crops["change"]) + len(crops["confidence"]))
    assert len(crops["change"]) >= 1
    probe = tmp_path / "probe.html"  # the page with the probe script first in <head>
    probe.write_text(page.read_text().replace("<head>", "<head>" + PROBE, 1))
    profile = tmp_path / "profile"
    base = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
            f"--user-data-dir={profile}", "--hide-scrollbars", "--window-size=1280,2400",
            "--virtual-time-budget=10000"]
    result, stderr = cdp_probe(browser, probe.as_uri(), profile)
    assert len(result["images"]) == n_img
    books = 0
    for img in result["images"]:
        assert img["complete"] and img["w"] > 0 and img["h"] > 0, img
        assert img["flat"] is False, f"blank image: {img}"
        if img["alt"].startswith("flipbook"):  # it plays: its frames differ, in every panel
            books += 1
            n_frames = len(page_data(page)["crops"]["change"][0]["flipbook"])
            assert img["animated"] and img["count"] == n_frames > 1, img
            assert img["changed"] == [True] * (3 if variant == "full" else 2), img
    assert books == len(crops["change"]) + len(crops["confidence"])
    assert result["errors"] == []
    console = [ln for ln in stderr.splitlines() if "CONSOLE" in ln or "Uncaught" in ln]
    assert console == [], console
    shot_png = tmp_path / "page.png"
    res = subprocess.run(base + [f"--screenshot={shot_png}", page.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert shot_png.is_file(), res.stderr[-2000:]
    import matplotlib.image as mpimg
    px = mpimg.imread(str(shot_png))
    assert px.shape[:2] == (2400, 1280) and float(px[..., :3].std()) > 0.05


# ----------------------------------------------------------------------------- readability
def test_figures_have_no_overlapping_text(simple, tmp_path):
    from quieten import plots, report
    shot, paths, out, _ = simple
    page = tmp_path / "r.html"
    rep = report.build_report(paths["noisy"], out, page, reference=paths["reference"])
    plt = plots.pyplot()
    fig = report.flicker_figure(rep.data, plt)
    assert plots.overlapping_texts(fig) == []
    plt.close(fig)
    conf = np.linspace(0, 5, W * H).reshape(H, W)
    fig = report.confidence_figure([(1, conf, 5 - conf, 5), (3, conf, 5 - conf, 5)], plt)
    assert plots.overlapping_texts(fig) == []
    plt.close(fig)
    fig, ax = plt.subplots()  # the check finds what it is meant to find
    ax.text(0.5, 0.5, "overlapping")
    ax.text(0.5, 0.5, "labels")
    assert ("overlapping", "labels") in plots.overlapping_texts(fig)
    plt.close(fig)


def test_frontier_plot_labels_and_log_ticks_do_not_overlap(tmp_path):
    """scripts/frontier.py, run as a user runs it, on a made-up report whose points cluster like
    the recorded one (four quieten points within a few percent of each other): it exits 1 on
    any overlapping text in its figure."""
    methods = {"noisy": (0.0, 0.022, 0.03), "mean": (0.05, 0.0058, 0.0045),
               "stage3": (0.09, 0.0061, 0.0047), "stage4": (0.11, 0.0027, 0.0021),
               "oidn": (0.08, 0.0059, 0.0062), "quieten": (0.2, 0.0149, 0.0160),
               "preset:fast": (0.1, 0.0273, 0.0280), "preset:balanced": (0.18, 0.0156, 0.0162),
               "preset:quality": (0.21, 0.0147, 0.0158), "quieten+oidn": (0.3, 0.0073, 0.0085)}
    shot = {"size": [180, 320], "methods": {m: {"seconds": s, "metrics": {"relmse": r, "flicker": f}}
                                           for m, (s, r, f) in methods.items()}}
    rep = {"shots": {"fast_object": shot, "dynamic_light": shot}, "device": "test",
           "sweep": {"fast_object": {f"r{i}": {"seconds": 0.1 + 0.03 * i, "relmse": 0.01 + 0.001 * i,
                                              "flicker": 0.012} for i in range(5)}},
           "sweep_frames": "6-9"}
    src, png = tmp_path / "q.json", tmp_path / "f.png"
    src.write_text(json.dumps(rep))
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "frontier.py"), str(src),
                          "--png", str(png)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    assert png.stat().st_size > 10_000 and "dominat" in run.stdout.lower()


# ----------------------------------------------------------------------------- bad input
def _err(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    return err[-1] if err else ""


def test_denoised_frames_without_input_are_bad_input(simple, tmp_path, capsys):
    shot, paths, out, _ = simple
    den = tmp_path / "den"
    shutil.copytree(Path(out).parent, den)
    shutil.copy(den / "s.0005.exr", den / "s.0009.exr")
    page = tmp_path / "r.html"
    assert _report([paths["noisy"], "-d", den / "s.####.exr", "-o", page]) == 2
    assert "input frame 9" in _err(capsys) and not page.exists()
    assert _report([paths["noisy"], "-d", out, "-o", page, "--frames", "3-7"]) == 2
    assert "denoised frame 6 does not exist" in _err(capsys) and not page.exists()
    empty = tmp_path / "none" / "s.####.exr"
    assert _report([paths["noisy"], "-d", empty, "-o", page]) == 2
    assert "no denoised frames" in _err(capsys)


def test_size_and_pass_mismatch_are_bad_input(simple, tmp_path, capsys):
    shot, paths, out, _ = simple
    page = tmp_path / "r.html"
    small = synthetic.make_shot(W - 8, H, shot.frames, camera="pan", spp=4, seed=3)
    p = small.write(tmp_path / "small", "s.####.exr", reference=False, truth=False)
    assert _report([paths["noisy"], "-d", p["noisy"], "-o", page]) == 2
    assert "frame size 32x24" in _err(capsys) and not page.exists()
    assert _report([paths["noisy"], "-d", out, "-o", page, "--pass", "diffuse"]) == 2
    assert "no pass 'diffuse'" in _err(capsys) and not page.exists()


def test_denoised_without_pass_names_it(simple, tmp_path, capsys):
    shot, paths, out, _ = simple
    den = tmp_path / "den"
    den.mkdir()
    for f in range(1, shot.frames + 1):  # denoised frames holding only an 'other' layer
        im = exr.read_exr(FramePattern(out).path(f))
        rgb = im.get_pass("")
        synthetic._write_exr(den / f"s.{f:04d}.exr",
                             [("", {f"other.{c}": rgb[k] for k, c in enumerate("RGB")})], {})
    page = tmp_path / "r.html"
    assert _report([paths["noisy"], "-d", den / "s.####.exr", "-o", page]) == 2
    line = _err(capsys)
    assert "s.0001.exr" in line and "no pass" in line and "another --pass" in line
    assert not page.exists()


def test_missing_reference_frames(simple, tmp_path, capsys, caplog):
    shot, paths, out, _ = simple
    ref = tmp_path / "ref"
    shutil.copytree(Path(paths["reference"]).parent, ref)
    (ref / "s.0003.exr").unlink()
    page = tmp_path / "r.html"
    assert _report([paths["noisy"], "-d", out, "-o", page, "--reference", ref / "s.####.exr"]) == 0
    data = page_data(page)
    assert any("reference frame(s) missing: 3" in n for n in data["notes"])
    assert "reference frame(s) missing: 3" in page.read_text()
    row3 = data["per_frame"][2]
    assert row3["relmse_denoised"] is None and data["per_frame"][1]["relmse_denoised"] is not None
    assert [p["flicker_denoised"] is None for p in data["pairs"]] == [False, True, True, False]
    assert "reference frame(s) missing: 3" in caplog.text  # also said on stderr
    page2 = tmp_path / "r2.html"
    assert _report([paths["noisy"], "-d", out, "-o", page2, "--reference",
                    tmp_path / "nothing" / "s.####.exr"]) == 2
    assert "no reference frame" in _err(capsys) and not page2.exists()


def test_matplotlib_missing_is_exit_2(simple, tmp_path, capsys, monkeypatch):
    shot, paths, out, _ = simple
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    page = tmp_path / "r.html"
    assert _report([paths["noisy"], "-d", out, "-o", page]) == 2
    assert "pip install 'quieten[report]'" in _err(capsys) and not page.exists()


def test_write_is_atomic(simple, tmp_path, capsys, monkeypatch):
    from quieten import atomic
    shot, paths, out, _ = simple
    page = tmp_path / "r.html"
    page.write_text("previous page")
    # bad input after an existing page: the page stays as it was
    assert _report([paths["noisy"], "-d", out, "-o", page, "--frames", "1-9"]) == 2
    assert page.read_text() == "previous page"

    def broken(src, dst):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(atomic.os, "replace", broken)
    assert _report([paths["noisy"], "-d", out, "-o", page]) == 4
    assert "No space left on device" in _err(capsys)
    assert page.read_text() == "previous page"
    assert [p.name for p in tmp_path.iterdir()] == ["r.html"]  # no temp file left


def test_demo_writes_a_report(tmp_path, capsys, device):
    from quieten.demo import run_demo
    summary = run_demo(tmp_path / "demo", device=None, width=W, height=H, frames=4)
    printed = capsys.readouterr().out
    assert f"report:    {summary['report']}" in printed
    data = page_data(Path(summary["report"]))
    assert data["reference"] and data["per_frame"][0]["confidence_mean"] is not None


def test_view_transform_windows_and_sheet_step():
    """The documented view transform (sRGB curve, 2^EV, NaN in magenta), the crop search (finds
    a planted patch, non-overlapping), and the sheet's subsampling step."""
    from quieten import report
    img = np.zeros((3, 4, 5), np.float32)
    img[:, 0, 0] = 0.18
    img[:, 0, 1] = np.nan
    img[:, 0, 2] = 0.002  # the linear segment: 12.92 x
    img[:, 0, 3] = 0.09
    v = report.view(img)
    assert v.shape == (4, 5, 3) and v.dtype == np.uint8
    assert tuple(v[0, 0]) == (118,) * 3  # 1.055 * 0.18^(1/2.4) - 0.055 = 0.4614
    assert tuple(v[0, 1]) == report.NAN_COLOUR
    assert tuple(v[0, 2]) == (round(12.92 * 0.002 * 255),) * 3
    assert tuple(report.view(img, exposure=1.0)[0, 3]) == (118,) * 3  # 2^1 x 0.09 = 0.18
    assert tuple(report.view(img[:1])[0, 0]) == (118,) * 3  # one channel: grey
    plane = np.zeros((30, 40))
    plane[5:13, 20:28] = 1.0
    plane[20:26, 2:8] = 0.5
    wins = report.best_windows(plane, 8, 3)
    assert wins[0] == (1.0, 5, 20)
    assert wins[1][0] == pytest.approx(36 * 0.5 / 64)  # the 0.5 patch, whole in a window
    for a in wins:
        for b in wins:
            assert a is b or abs(a[1] - b[1]) >= 8 or abs(a[2] - b[2]) >= 8  # no overlap
    assert report.best_windows(-plane, 8, 1, largest=False)[0] == (-1.0, 5, 20)
    assert [report.sheet_step(w) for w in (40, 960, 961, 1920, 3840)] == [1, 1, 2, 2, 4]


# ----------------------------------------------------------------------------- colour, flipbooks
def test_ocio_view_by_default_named_on_the_page(simple, tmp_path):
    """With PyOpenColorIO (the report extra) the page goes through the built-in cg-config's
    default display and view from the input's colour space (no chromaticities: Rec.709 linear),
    pixel for pixel what OCIO's own processor gives, and says so."""
    OCIO = pytest.importorskip("PyOpenColorIO")
    from quieten import report
    shot, paths, out, _ = simple
    page = tmp_path / "r.html"
    rep = report.build_report(paths["noisy"], out, page)
    vt = rep.data["view_transform"]
    cfg = OCIO.Config.CreateFromFile("ocio://cg-config-latest")
    display = cfg.getDefaultDisplay()
    assert vt["kind"] == "ocio" and vt["config"] == "ocio://cg-config-latest"
    assert (vt["colorspace"], vt["display"], vt["view"]) == (
        "Linear Rec.709 (sRGB)", display, cfg.getDefaultView(display))
    text = page.read_text()
    named = re.search(r"<p class='meta' id='view-transform'>(.*?)</p>", text, re.S).group(1)
    for fact in ("ocio://cg-config-latest", vt["colorspace"], vt["display"], vt["view"]):
        assert report.html.escape(fact) in named
    cpu = cfg.getProcessor(OCIO.DisplayViewTransform(
        src="lin_rec709_scene", display=display, view=vt["view"])).getDefaultCPUProcessor()
    img = shot.noisy[0][:3]
    expect = np.ascontiguousarray(img.transpose(1, 2, 0).reshape(-1, 3), np.float32)
    cpu.applyRGB(expect)
    expect = np.rint(np.clip(expect, 0, 1) * 255).astype(np.uint8).reshape(H, W, 3)
    tf = report.choose_view()
    assert np.array_equal(tf.apply(img), expect)
    assert not np.array_equal(tf.apply(img), report.view(img))  # not the sRGB curve


def test_input_colour_space_from_the_header():
    OCIO = pytest.importorskip("PyOpenColorIO")
    from quieten import colour
    cfg = OCIO.Config.CreateFromFile(colour.BUILTIN_CONFIG)
    ap1 = (0.713, 0.293, 0.165, 0.830, 0.128, 0.044, 0.32168, 0.33767)
    assert colour.input_colorspace(cfg, {"colorInteropID": "lin_ap1_scene"})[0] == "ACEScg"
    assert colour.input_colorspace(cfg, {"chromaticities": ap1})[0] == "ACEScg"
    assert colour.input_colorspace(cfg, {})[0] == "Linear Rec.709 (sRGB)"
    odd = (0.6, 0.3, 0.3, 0.6, 0.2, 0.1, 0.3, 0.3)
    name, why = colour.input_colorspace(cfg, {"chromaticities": odd})
    assert name == "ACEScg" and "scene_linear role" in why  # the cg-config's scene_linear
    tf = colour.choose_view(colorspace="ACES2065-1", display="sRGB - Display", view="Raw")
    assert tf.record["colorspace"] == "ACES2065-1" and tf.record["view"] == "Raw"


def test_colour_options_bad_input_and_srgb_without_ocio(simple, tmp_path, capsys, monkeypatch):
    from quieten import colour
    shot, paths, out, _ = simple
    page = tmp_path / "r.html"
    if colour._ocio_module() is not None:
        assert _report([paths["noisy"], "-d", out, "-o", page, "--display", "Nope"]) == 2
        assert "--display 'Nope': not a display of ocio://cg-config-latest" in _err(capsys)
        assert _report([paths["noisy"], "-d", out, "-o", page, "--ocio", tmp_path / "x.ocio"]) == 2
        assert "cannot load it" in _err(capsys) and not page.exists()
    assert _report([paths["noisy"], "-d", out, "-o", page, "--no-ocio"]) == 0
    assert page_data(page)["view_transform"] == {"kind": "srgb"}
    assert "IEC 61966-2-1" in page.read_text()
    monkeypatch.setattr(colour, "_ocio_module", lambda: None)  # PyOpenColorIO not installed
    assert _report([paths["noisy"], "-d", out, "-o", page]) == 0
    assert page_data(page)["view_transform"] == {"kind": "srgb"}
    assert _report([paths["noisy"], "-d", out, "-o", page, "--view", "Raw"]) == 2
    assert "--view need PyOpenColorIO" in _err(capsys)


def test_flipbook_frames_are_the_crops_of_each_frame(simple, tmp_path):
    """Decoded with Pillow: one frame per flipbook frame, each the noisy | denoised | reference
    crops of that frame through the page's transform, at 4x, in sync."""
    from PIL import Image
    from quieten import report
    shot, paths, out, _ = simple
    page = tmp_path / "r.html"
    rep = report.build_report(paths["noisy"], out, page, reference=paths["reference"],
                              view_options={"use_ocio": False})
    text = page.read_text()
    uris = re.findall(r'<img src="data:image/png;base64,([^"]+)" alt="flipbook frame', text)
    crops = rep.data["crops"]["change"] + rep.data["crops"]["confidence"]
    assert len(uris) == len(crops) >= 2
    import base64
    import io as _io
    for uri, crop in zip(uris, crops):
        im = Image.open(_io.BytesIO(base64.b64decode(uri)))
        assert im.n_frames == len(crop["flipbook"]) == shot.frames  # 5 frames < FLIPBOOK_FRAMES
        assert im.info["loop"] == 0 and im.info["duration"] == round(1000 / report.FLIPBOOK_FPS)
        c, y, x = crop["size"], crop["y"], crop["x"]
        for i, f in enumerate(crop["flipbook"]):
            im.seek(i)
            got = np.asarray(im.convert("RGB"))
            panels = [shot.noisy[f - 1], _read(out, f), shot.clean[f - 1]]
            want = report.flipbook_strip([report.view(p[:3, y:y + c, x:x + c]) for p in panels])
            assert np.array_equal(got, want), (crop, f)
    assert report.flipbook_frames(list(range(1, 101)), 50, 24) == list(range(38, 62))
    assert report.flipbook_frames(list(range(1, 101)), 99, 24) == list(range(77, 101))
    assert report.flipbook_frames([1, 2, 3], 1, 24) == [1, 2, 3]
