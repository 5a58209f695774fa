"""The noisy-guidance benchmark's ablation sheet: one row per variant, the layout's size."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "noisy_guidance.py"


def _benchmark():
    spec = importlib.util.spec_from_file_location("noisy_guidance", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_sheet_has_one_row_per_variant_and_the_table_a_noise_column(tmp_path, capsys):
    bench = _benchmark()
    argv = ["--scenes", "flag", "--quick", "--frames", "4", "--steps", "2", "--sigmas", "1"]
    argv += ["--noise", "latent", "--variants", "vertex,rig,jdf,jdf+lgsr", "--threads", "1"]
    argv += ["--sheet", str(tmp_path / "sheets"), "--json", str(tmp_path / "bench.json")]
    assert bench.main(argv) == 0
    png = tmp_path / "sheets" / "flag_s1_latent.png"
    with Image.open(png) as img:
        size, pixels = img.size, np.asarray(img.convert("RGB"))
    # rows truth, vertex, rig, jdf, jdf+lgsr; columns the 4 frames (L = 4: one each)
    assert size == bench.sheet_size(5, 4)
    w, h = bench.SHEET_LABEL[0] + 4 * bench.SHEET_CELL, bench.SHEET_LABEL[1] + 5 * bench.SHEET_CELL
    assert size == (w, h)
    # every cell shows the mesh (non-white pixels), and the truth row has no red faces
    cell = bench.SHEET_CELL
    for r in range(5):
        for c in range(4):
            y, x = bench.SHEET_LABEL[1] + r * cell, bench.SHEET_LABEL[0] + c * cell
            block = pixels[y : y + cell, x : x + cell].astype(int)
            assert (block.min(-1) < 200).mean() > 0.02
            if r == 0:
                red = (block[..., 0] > 150) & (block[..., 1] < 60) & (block[..., 2] < 60)
                assert not red.any()
    records = json.loads((tmp_path / "bench.json").read_text())
    runs = [r for r in records if r["sigma"] is not None]
    assert [r["variant"] for r in runs] == ["vertex", "rig", "jdf", "jdf+lgsr"]
    assert {r["noise"] for r in runs} == {"latent"}
    assert "| flag | 1 | latent | rig |" in capsys.readouterr().out
