"""The demo end to end at a tiny setting: report contract and valid PNG figures."""
import json

from PIL import Image

from gsplatloc.cli.demo import run_demo

VARIANT_KEYS = {"num_queries", "num_localized", "median_translation_cm", "median_rotation_deg", "recall",
                "timing_s", "per_query"}


def test_demo_pipeline(tmp_path, capsys):
    out = tmp_path / "demo"
    # the smallest setting found at which the demo localizes every query (192x144 with 10
    # views at 40-300 iterations localized 0-2 of 3): about 25 s on 2 cores
    run_demo(out, iterations=300, device="cpu", progress=False,
             scene_options=dict(width=256, height=192, num_mapping=24, num_query=3))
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
    # it localizes its queries: every one, by every variant, within a bound of about twice
    # the worst median it printed over seeds 0-2 (Coarse 0.70-4.59 cm / 0.15-0.99 deg, Base
    # 1.04-2.18 / 0.19-0.42, Fine 0.62-2.29 / 0.15-0.37, each 3/3)
    summary = printed[printed.index("summary:"):].splitlines()[0]
    for name, (max_cm, max_deg) in {"coarse": (10.0, 2.5), "base": (5.0, 1.0), "fine": (5.0, 1.0)}.items():
        b = rep["variants"][name]
        assert b["num_localized"] == 3 and all(q["localized"] for q in b["per_query"]), (name, b["per_query"])
        cm, deg = b["median_translation_cm"], b["median_rotation_deg"]
        assert cm < max_cm and deg < max_deg, (name, cm, deg)
        assert f"{name} {cm:.2f} cm / {deg:.3f} deg (3/3)" in summary, (name, summary)
