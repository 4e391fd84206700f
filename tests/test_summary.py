"""run/eval/summary.html (polgs.summary): loss curve from log.jsonl, config, timing; escaped view names."""

import json
import re
import xml.etree.ElementTree as ET

from polgs.config import FitConfig, replace
from polgs.summary import loss_series, write_summary

EVIL = '<script>alert("x")</script>'


def _metrics(names):
    pv = [{"view": n, "normal_mae_deg": 3.0, "psnr_s0": 30.0, "aop_err_deg": 5.0, "aop_flip_frac": 0.1,
           "dop_err": 0.01, "specular_share": None} for n in names]
    return {"normal_mae_deg": 3.0, "psnr_s0": 30.0, "views": len(pv), "per_view": pv}


def _run(tmp_path, log=True, config=True, fit=True):
    run = tmp_path / "run"
    run.mkdir()
    if log:
        recs = [{"iteration": i, "loss": 1.0 / i, "l_rgb": 0.5 / i, "l_pol": 0.0 if i < 3 else 0.1 / i,
                 "surfels": 100 + i, "it_per_s": 2.0 + i} for i in range(1, 7)]
        text = "".join(json.dumps(r) + "\n" for r in recs) + '{"iteration": 7, "lo'  # killed mid-line
        (run / "log.jsonl").write_text(text)
    if config:
        cfg = replace(FitConfig(iterations=6), lr_means=0.00042).to_json()
        (run / "config.json").write_text(json.dumps(cfg))
    if fit:
        (run / "fit_summary.json").write_text(json.dumps({"views": 2, "surfels": 106, "train_seconds": 12.34,
                                                          "iterations": 6, "peak_rss_mb": 321.0,
                                                          "machine": {"backend": "llvm", "threads": 2, "cores": 2,
                                                                      "tile_layout": "4/4/4/4", "cpu": "znver2",
                                                                      "vector_width": 8, "gathers": "vector"}}))
    return run


def test_page_has_the_curve_config_timing_and_escapes_view_names(tmp_path):
    run = _run(tmp_path)
    page_path = run / "eval" / "summary.html"
    write_summary(page_path, _metrics([EVIL, "v1"]), run, eval_seconds=1.5)
    page = page_path.read_text()
    assert "<script" not in page and "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in page
    # the curve: an SVG that parses, one polyline per series; l_pol is drawn only where it is positive
    svg = ET.fromstring(re.search(r"<svg.*?</svg>", page, re.S).group(0))
    lines = {p.get("data-series"): p.get("points").split() for p in svg.iter("{http://www.w3.org/2000/svg}polyline")}
    assert set(lines) == {"loss", "l_rgb", "l_pol"}
    assert len(lines["loss"]) == 6 and len(lines["l_pol"]) == 4
    xy = [tuple(map(float, p.split(","))) for p in lines["loss"]]
    assert all(a[0] < b[0] for a, b in zip(xy, xy[1:]))  # iteration grows to the right
    assert all(a[1] < b[1] for a, b in zip(xy, xy[1:]))  # a falling loss goes down (SVG y grows downwards)
    assert "1 line(s) that are not a log record" in page  # the partial last line is named, not drawn
    # config (nested groups flattened), timing
    assert "<td>optim.lr_means</td><td>0.00042</td>" in page and re.search(r"<td>densify\.\w+</td>", page)
    assert "<td>training (s)</td><td>12.3</td>" in page and "<td>peak memory (MB)</td><td>321</td>" in page
    assert "<td>it/s (last logged)</td><td>8</td>" in page and "<td>evaluation (s)</td><td>1.5</td>" in page
    assert ("<td>trained on</td><td>llvm, 2 threads of 2 cores, znver2 (8 lanes, vector gathers), tile layout 4/4/4/4"
            "</td>") in page
    assert not list(page_path.parent.glob("*.part"))


def test_missing_run_files_are_named_on_the_page(tmp_path):
    run = _run(tmp_path, log=False, config=False, fit=False)
    write_summary(run / "summary.html", _metrics(["v0"]), run)
    page = (run / "summary.html").read_text()
    for f in ("log.jsonl", "config.json", "fit_summary.json"):
        assert f"the run has no {f}" in page
    assert "<svg" not in page


def test_loss_series_takes_loss_and_every_l_term():
    recs = [{"iteration": 1, "loss": 2.0, "l_new_term": 0.5, "surfels": 9, "it_per_s": 1.0},
            {"iteration": 2, "loss": float("nan"), "l_new_term": 0.25}]
    s = loss_series(recs)
    assert s == {"loss": [(1.0, 2.0)], "l_new_term": [(1.0, 0.5), (2.0, 0.25)]}
