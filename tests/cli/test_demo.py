"""The demo end to end at a tiny setting: report contract and valid PNG figures."""
import json

from PIL import Image

from gsplatloc.cli.demo import run_demo

VARIANT_KEYS = {"num_queries", "num_localized", "median_translation_cm", "median_rotation_deg", "recall",
                "timing_s", "per_query"}


def test_demo_pipeline(tmp_path, capsys):
    out = tmp_path / "demo"
    run_demo(out, iterations=40, device="cpu", progress=False,
             scene_options=dict(width=192, height=144, num_mapping=10, num_query=3))
    rep = json.loads((out / "REPORT.json").read_text())
    assert {"scene", "map", "device", "variants"} <= set(rep)
    assert set(rep["variants"]) == {"coarse", "base", "fine"}
    for block in rep["variants"].values():
        assert VARIANT_KEYS <= set(block)
        assert set(block["recall"]) == {"10cm_5deg", "5cm_5deg", "2cm_2deg", "1cm_1deg"}
        assert set(block["timing_s"]) == {"features", "matching", "pnp", "render", "refine", "total"}
        assert block["num_queries"] == 3 and len(block["per_query"]) == 3
        for q in block["per_query"]:
            assert {"name", "translation_cm", "rotation_deg", "localized", "num_inliers", "time_s"} <= set(q)
    for name in ("error_cdf", "warp_refinement", "accuracy_vs_iteration", "top_down"):
        path = out / f"{name}.png"
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        with Image.open(path) as im:
            im.verify()
        assert rep["figures"][name] == path.name
    assert (out / "map" / "map.ply").exists() and (out / "scene" / "test.txt").exists()
    printed = capsys.readouterr().out
    assert "summary:" in printed and "median cm" in printed
