"""Provenance in the output headers (quieten.provenance, docs/farm.md): the ``quieten``
attribute (version, the settings record), ``quieten.inputs`` (the frame's window: frame, file
name, bytes), and the input's ``chromaticities`` and ``colorInteropID`` kept as read. Read back
from the files; and the farm contract still holds with them (chunks write the bytes of the
whole-shot run, --skip-existing keeps the frames). A 32x16, 5-frame synthetic shot, radius 1.
"""
import json
import logging

import OpenEXR

from quieten import exr, synthetic
from quieten.cli import main
from quieten.frames import FramePattern
from quieten.provenance import INPUTS_ATTRIBUTE
from quieten.version import __version__

AP1 = (0.713, 0.293, 0.165, 0.830, 0.128, 0.044, 0.32168, 0.33767)


def test_provenance_read_back_and_chunks_write_the_same_bytes(tmp_path, device, caplog):
    shot = synthetic.make_shot(32, 16, 5, camera="pan", spp=4, seed=2)
    paths = shot.write(tmp_path / "in", "s.####.exr", reference=False, truth=False)
    inp = FramePattern(paths["noisy"])
    for f in range(1, 6):  # an ACEScg render: its colour attributes must survive
        src = OpenEXR.File(str(inp.path(f)))
        src.header()["chromaticities"] = AP1
        src.header()["colorInteropID"] = "lin_ap1_scene"
        src.write(str(inp.path(f)))
    whole, chunked = tmp_path / "w" / "s.####.exr", tmp_path / "c" / "s.####.exr"
    common = [str(paths["noisy"]), "--radius", "1", "--id", "Pref", "--motion", "motion"]
    assert main(["denoise", *common, "-o", str(whole)]) == 0
    for frames in ("1-2", "3", "4-5"):
        assert main(["denoise", *common, "-o", str(chunked), "--frames", frames]) == 0
    out = FramePattern(whole)
    for f in range(1, 6):
        assert out.path(f).read_bytes() == FramePattern(chunked).path(f).read_bytes(), f
        header = exr.read_header(out.path(f)).parts[0].header
        rec = json.loads(header[exr.QUIETEN_ATTRIBUTE])
        assert rec["version"] == __version__ and rec["settings"]["radius"] == 1
        assert rec["settings"]["ident"] == "Pref" and rec["settings"]["motion"] == "motion"
        window = [g for g in (f - 1, f, f + 1) if 1 <= g <= 5]
        assert json.loads(header[INPUTS_ATTRIBUTE]) == [
            {"frame": g, "file": inp.path(g).name, "bytes": inp.path(g).stat().st_size}
            for g in window]
        assert header["colorInteropID"] == "lin_ap1_scene"
        assert tuple(round(v, 5) for v in header["chromaticities"]) == AP1
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="quieten"):
        assert main(["denoise", *common, "-o", str(chunked), "--skip-existing"]) == 0
    assert "skipping 5 frame(s) whose output exists" in caplog.text
