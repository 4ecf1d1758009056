"""The study scripts run end to end at a tiny size (they cannot rot)."""

import importlib.util
import json

import numpy as np
import pytest
from helpers import ROOT


def _module(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_accuracy_vs_time_smoke(tmp_path):
    avt = _module("accuracy_vs_time")
    argv = ["--size", "4", "--spp-max", "32", "--depths", "2", "--scenes", "thin", "--ref-spp", "64",
            "--ref-depth", "4", "--bias-spp", "16", "--repeats-small", "2", "--estimators",
            "freeflight+equiangular", "--out", str(tmp_path), "--no-progress"]
    avt.main(argv)
    res = json.loads((tmp_path / "accuracy_vs_time.json").read_text())
    runs = res["scenes"]["thin"]["runs"]
    assert {r["estimator"] for r in runs} == {"freeflight+equiangular"}
    assert {r["spp"] for r in runs} == {1, 2, 16, 32}
    assert all(r["seconds"] > 0 and r["rel_rmse"] >= 0 for r in runs)
    for f in ("accuracy_vs_time.md", "accuracy_vs_time.png", "depth_bias.png"):
        assert (tmp_path / f).stat().st_size > 0
    md = (tmp_path / "accuracy_vs_time.md").read_text()
    assert "Command: `python experiments/accuracy_vs_time.py`" in md and "Conclusion:" in md
    assert list((tmp_path / "reference").glob("thin_4x4_*.exr"))
    assert res["scenes"]["thin"]["reference_wall_s"] is not None
    # a second run reuses the cached reference
    assert avt.reference("thin", avt.parse_args(argv))[2] is None


def test_notebook_runs_at_a_tiny_size(tmp_path):
    """experiments/fit_fog.ipynb executes top to bottom (parameters cell replaced)."""
    import nbclient
    import nbformat

    nb = nbformat.read(ROOT / "experiments" / "fit_fog.ipynb", as_version=4)
    params = [c for c in nb.cells if c.cell_type == "code"][0]
    assert "SIZE" in params.source
    from helpers import FIT_CONFIG, FIT_SIZE

    # the fit tests' size and settings, so the kernel loads the session's compiled fit step
    params.source = (f"SIZE = {FIT_SIZE}\nTARGET_SPP = 16\nFIT_SPP = {FIT_CONFIG.spp}\n"
                     f"FIT_DEPTH = {FIT_CONFIG.max_depth}\nTOL = 0.01\nMAX_STEPS = 2")
    for c in nb.cells:  # run from a temporary copy of experiments/
        if c.cell_type == "code":
            c.source = c.source.replace('"../scenes/', f'"{ROOT}/scenes/')
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    assert (tmp_path / "fit_convergence.png").stat().st_size > 0
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "sigma_s" in outputs and "sigma_t" in outputs


def test_path_tails_hill_recovers_a_pareto_tail_index():
    """path_tails' Hill estimate of Pareto(alpha) samples is within 4 of its standard
    errors (alpha / sqrt(k)) of alpha, for a light and a heavy tail; and the top
    share of equal values is the fraction itself."""
    import numpy as np

    pt = _module("path_tails")
    rng = np.random.default_rng(0)
    k = 2000
    for alpha in (1.5, 3.0):
        x = np.sort(rng.pareto(alpha, 200_000) + 1.0)[::-1]
        assert abs(pt.hill(x, k) - alpha) < 4 * alpha / np.sqrt(k)
    t = pt.tails(np.ones((100, 4, 5)))
    assert t["paths"] == 2000 and abs(t["top_share"]["0.001"] - 0.001) < 1e-3


def test_recovery_and_bias_studies_run_at_a_tiny_size(tmp_path):
    """fit_fog.py's recovery part and fit_bias.py end to end at the fit tests' size and
    settings (so they reuse the session's compiled fit)."""
    from helpers import FIT_CONFIG, FIT_SIZE

    ff = _module("fit_fog")
    small = ["--size", str(FIT_SIZE), "--spp", str(FIT_CONFIG.spp), "--max-depth", str(FIT_CONFIG.max_depth),
             "--out", str(tmp_path)]
    ff.main(["--part", "recovery", "--truths", "cornell_fog", "--starts", "5x-dense", "--solvers", "gn",
             "--target-spp", "64", "--target-depth", str(FIT_CONFIG.max_depth), "--max-steps", "6"] + small)
    rec = json.loads((tmp_path / "fit_fog_recovery.json").read_text())
    assert len(rec["rows"]) == 1 and rec["rows"][0]["iterations"] == 6
    md = (tmp_path / "fit_fog_recovery.md").read_text()
    assert "Command: `python experiments/fit_fog.py --part recovery" in md and "Conclusion: `gn`" in md
    fb = _module("fit_bias")
    # (tol 0 for both protocols: one compiled update)
    fb.main(["--keys", "2", "--truth-steps", "6", "--max-steps", "6", "--tol", "0", "--target-spp", "64"] + small)
    bias = json.loads(next(tmp_path.glob("fit_bias*.json")).read_text())
    assert {p: len(rows) for p, rows in bias["fits"].items()} == {"truth": 2, "start": 2}
    assert set(bias["summary"]["start"]["values"]) == {"sigma_s", "sigma_t"}
    assert bias["fits"]["start"][0]["values"]["sigma_t"]["err"] != bias["fits"]["truth"][0]["values"]["sigma_t"]["err"]
    md = next(tmp_path.glob("fit_bias*.md")).read_text()
    assert "| truth | sigma_t |" in md and "| start | sigma_s |" in md
    # one target for every key: the same fits' errors differ only by the fits' own noise
    fb.main(["--keys", "2", "--truth-steps", "6", "--protocols", "truth", "--shared-target", "--target-spp", "64"]
            + small)
    stem = tmp_path / f"fit_bias_grey_{FIT_SIZE}_d{FIT_CONFIG.max_depth}_truth_shared"
    shared = json.loads(stem.with_suffix(".json").read_text())
    assert len(shared["fits"]["truth"]) == 2 and "z_mc_rms" in shared["summary"]["truth"]["values"]["sigma_s"]
    assert shared["fits"]["truth"][0]["values"] == bias["fits"]["truth"][0]["values"]  # (key 0: its own target)
    md = stem.with_suffix(".md").read_text()
    assert "share one target" in md
    stem.with_suffix(".md").unlink()
    fb.main(["--keys", "2", "--truth-steps", "6", "--protocols", "truth", "--shared-target", "--target-spp", "64",
             "--report-only"] + small)
    assert stem.with_suffix(".md").read_text() == md  # (rewritten from the stored fits, none run)


def test_fit_settings_report_from_rows(tmp_path):
    """fit_settings.py's table and plot from the rows its subprocesses return (the
    fits themselves are the study's, measured in fresh processes)."""
    fs = _module("fit_settings")
    row = dict(key=1, iterations=10, result="successful", s_per_iteration=0.1, error={"sigma_s": 0.01, "sigma_t": 0.0},
               step_sd=None, pairs=1,
               timings=dict(trace=1.0, lower=0.5, compile=5.0, cache_load=0.0, solve=2.0, total=9.0),
               first={"0.02": dict(time=1.0, error={"sigma_s": 0.01, "sigma_t": 0.005})})
    a = fs.argparse.Namespace(size=8, keys=1, out=tmp_path)
    fs.write({"eq": [row]}, a)
    md = (tmp_path / "fit_settings.md").read_text()
    assert "| eq | 1.50 | 5.00 | 0.100 | 1.0 (1/1)" in md and (tmp_path / "fit_settings.png").stat().st_size > 0


def test_compare_mitsuba_report_rewrites_from_its_json(tmp_path):
    """--report-only rebuilds the Mitsuba comparison's markdown from the stored JSON
    (no Mitsuba needed): question, command, commit, table and conclusion."""
    import shutil

    shutil.copy(ROOT / "experiments" / "results" / "compare_mitsuba_cornell_fog.json", tmp_path)
    _module("compare_mitsuba").main(["--report-only", "--out", str(tmp_path)])
    md = (tmp_path / "compare_mitsuba_cornell_fog.md").read_text()
    assert md.startswith("# Does jaxvpt render what Mitsuba 3 renders")
    assert "Command: `python experiments/compare_mitsuba.py" in md and "Conclusion: the two renderers agree" in md


def test_fastmath_and_path_tails_studies_run_at_a_tiny_size(tmp_path):
    _module("fastmath_cost").main(["--n", "4096", "--out", str(tmp_path)])
    md = (tmp_path / "fastmath_cost.md").read_text()
    assert "| atan2(y, x) |" in md and "Conclusion: fastmath is" in md
    _module("path_tails").main(["--specs", "cornell_fog:4", "--renders", "32", "--out", str(tmp_path)])
    md = (tmp_path / "path_tails.md").read_text()
    assert "| cornell_fog | 4 | freeflight |" in md and "Conclusion:" in md


def test_real_fog_study_runs_at_a_tiny_size(tmp_path):
    """fit_real_fog.py end to end at the fit tests' size and settings (two steps per fit):
    targets, fits of every case, JSON, table and plot; a second run of one case keeps
    the other cases' rows."""
    from helpers import FIT_CONFIG, FIT_SIZE

    common = ["--size", str(FIT_SIZE), "--target-spp", "16", "--targets", "1", "--max-steps", "2",
              "--spp", str(FIT_CONFIG.spp), "--max-depth", str(FIT_CONFIG.max_depth), "--out", str(tmp_path)]
    study = _module("fit_real_fog")
    study.main(common)
    rows = json.loads((tmp_path / "fit_real_fog.json").read_text())["rows"]
    assert [r["case"] for r in rows] == ["hg"] * 2 + ["exposure"] * 2 + ["rgb"] * 2
    assert set(rows[0]["err"]) == {"sigma_s", "sigma_t", "g"}
    assert set(rows[2]["err"]) == {"sigma_s", "sigma_t", "exposure"}
    assert [len(rows[-1]["err"][p]) for p in ("sigma_s", "sigma_t")] == [3, 3]
    assert [r["start"] for r in rows[:2]] == ["2.5x-dense, g 0.3", "2.5x-thin, g 0.9"]
    md = (tmp_path / "fit_real_fog.md").read_text()
    assert all(len({r["key"] for r in rows if r["case"] == c}) == 2 for c in ("hg", "exposure", "rgb"))  # (own keys)
    assert "Command: `python experiments/fit_real_fog.py --size" in md and "| rgb | 0 | 2.5x-thin | 600 |" in md
    assert "reached the tolerance" in md
    assert (tmp_path / "fit_real_fog.png").stat().st_size > 0
    study.main(common + ["--cases", "exposure"])
    again = json.loads((tmp_path / "fit_real_fog.json").read_text())["rows"]
    assert [r["case"] for r in again] == ["hg"] * 2 + ["rgb"] * 2 + ["exposure"] * 2
    assert "; then `python experiments/fit_real_fog.py --size" in (tmp_path / "fit_real_fog.md").read_text()
    with pytest.raises(SystemExit):
        study.parse_args(["--cases", "smoke"])


def test_suite_compiles_report_sums_per_test(tmp_path, capsys):
    """suite_compiles.py's report adds up each test's compilations over its parameters and
    the workers' files, and ranks the tests by backend compile time."""
    sc = _module("suite_compiles")
    rows = {"gw0": [["t.py::a[1]", "backend_compile_duration", "jit(f)", 2.0],
                    ["t.py::a[2]", "backend_compile_duration", "jit(g)", 1.5],
                    ["t.py::a[2]", "jaxpr_trace_duration", "f", 0.25]],
            "gw1": [["t.py::b", "backend_compile_duration", "jit(h)", 3.0],
                    [None, "compile_time_saved_sec", "jit(f)", 1.0]]}
    for worker, r in rows.items():
        (tmp_path / f"p.{worker}.json").write_text(json.dumps(r))
    sc.report(str(tmp_path / "p"), top=5)
    out = capsys.readouterr().out
    assert "| backend_compile_duration | 3 | 6.5 |" in out and "| compile_time_saved_sec | 1 | 1.0 |" in out
    assert out.index("| t.py::a | 3.5 | 0.2 |") < out.index("| t.py::b | 3.0 | 0.0 |")  # (most first)


def test_fit_renderers_summary_is_the_ratio_of_means_with_its_error():
    """fit_renderers.py's comparison on synthetic rounds whose answer is known: the
    weighted sums' ratio and the mean shift, each within 4 of its standard error, and
    the standard error itself that of independent rounds."""
    fr = _module("fit_renderers")
    rng = np.random.default_rng(0)
    n = 400
    fit = 100.0 * (1.002 + 0.01 * rng.standard_normal(n))
    target = 100.0 * (1.0 + 0.01 * rng.standard_normal(n))
    shifts = list(np.array([0.003, -0.001]) + 0.02 * rng.standard_normal((n, 2)))
    s = fr.summary({"fit": list(fit), "target": list(target)}, shifts, ["sigma_s", "sigma_t"])
    assert s["rounds"] == n and abs(s["weighted_sum_diff"] - 0.002) < 4 * s["weighted_sum_se"]
    assert abs(s["weighted_sum_se"] / (0.01 * np.sqrt(2.0 / n)) - 1.0) < 0.15
    for name, true in (("sigma_s", 0.003), ("sigma_t", -0.001)):
        assert abs(s["shift"][name]["mean"] - true) < 4 * s["shift"][name]["se"]
