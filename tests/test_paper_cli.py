"""The Section 5 reproduction CLI (``python -m spacejax.paper``) and the plotting module."""

import json
import math

import numpy as np
import pytest

from spacejax import paper

# 12 s at 4 ms: past the joint-1 fault at 10 s (not the joint-2 one at 15 s), cheap to run.
SHORT = ["--t-final", "12", "--dt", "4e-3"]

FIGURES = ["fig2_tracking_5_1.png", "fig3_sliding_5_1.png", "fig4_fault_estimate_5_1.png",
           "fig5_tracking_5_2.png", "fig6_sliding_5_2.png", "fig7_fault_estimate_5_2.png",
           "fig_torque_5_1.png", "fig_torque_5_2.png"]
ROW_FIELDS = ["case", "controller", "label", "status", "t_fail", "rms_error", "rms_error_post",
              "rms_error_last", "max_error", "itae_post", "max_tau", "chattering",
              "lam_error_last", "lam_settling_time"]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "out"
    rc = paper.main(["--out", str(out), *SHORT])
    return rc, out


@pytest.mark.slow  # one short CLI run (three rollout compilations)
def test_short_run_writes_figures_and_tables(short_run):
    rc, out = short_run
    assert rc == 0
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    md = (out / "metrics.md").read_text()
    assert md.count("\n| 5.1 |") >= 3 and md.count("\n| 5.2 |") >= 3
    assert "RMS e, post-fault" in md and "λ̂ settling time" in md

    doc = json.loads((out / "metrics.json").read_text())  # strict JSON: no NaN / Infinity
    assert doc["config"]["t_final"] == 12 and doc["config"]["dt"] == 4e-3
    rows = doc["rows"]
    assert [(r["case"], r["controller"]) for r in rows] == [
        (c, k) for c in ("5.1", "5.2") for k in ("smftc_projected", "smftc_literal", "ctc")]
    for r in rows:
        for f in ROW_FIELDS:
            assert f in r, (r["controller"], f)
        assert r["status"] in ("ok", "non-finite", "bound exceeded")
        for f in ("max_tau", "chattering"):
            assert len(r[f]) == 2 and all(v is not None and v >= 0 for v in r[f])
        if r["status"] == "ok":
            assert r["t_fail"] is None
            for f in ("rms_error", "rms_error_post", "rms_error_last", "max_error", "itae_post"):
                assert len(r[f]) == 2 and all(v is not None and math.isfinite(v) for v in r[f])
        else:
            assert r["t_fail"] is not None and 0 < r["t_fail"] <= 12
        if r["controller"] == "ctc":
            assert r["lam_error_last"] is None and r["lam_settling_time"] is None
        else:
            assert len(r["lam_error_last"]) == 2
    by = {(r["case"], r["controller"]): r for r in rows}
    # case 5.1 is fault free: settling time does not apply, and every controller tracks
    assert by["5.1", "smftc_projected"]["lam_settling_time"] is None
    assert all(by["5.1", k]["status"] == "ok" for k in ("smftc_projected", "smftc_literal", "ctc"))
    # after the joint-1 fault CTC loses accuracy, the projected SMFTC does not. Measured on
    # this 12 s / 4 ms run (float64): post-fault RMS CTC (0.0924, 0.149) rad, SMFTC
    # (0.0155, 0.0199) rad, ratio (5.97, 7.50), unchanged by 1e-15 .. 1e-13 rad
    # perturbations of q_r(0). (Issue 16 quoted 25-32 for this ratio; that does not
    # reproduce here, so the threshold stays at 3, half the measured ratio.)
    assert by["5.2", "smftc_projected"]["status"] == "ok"
    sm_post = np.asarray(by["5.2", "smftc_projected"]["rms_error_post"])
    ct_post = np.asarray(by["5.2", "ctc"]["rms_error_post"])
    assert np.all(ct_post > 3 * sm_post), (ct_post, sm_post)
    assert np.all(sm_post < 0.15), sm_post  # ~10x the measured value
    assert np.all(ct_post > 0.009), ct_post  # ~1/10 of the measured value
    # the projection keeps lam_hat within its bounds
    lo, hi = doc["config"]["lam_bounds_projected"]
    r = by["5.2", "smftc_projected"]
    assert lo - 1e-12 <= min(r["lam_hat_min"]) and max(r["lam_hat_max"]) <= hi + 1e-12


@pytest.mark.slow  # one short CLI run (three rollout compilations)
def test_existing_output_dir_needs_force(short_run, capsys):
    rc, out = short_run
    assert rc == 0
    capsys.readouterr()
    assert paper.main(["--out", str(out), *SHORT]) == 2
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and "--force" in lines[0] and "Traceback" not in cap.err


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert paper.main(["--out", str(f), *SHORT]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize("argv, word", [
    (["--dt", "-1e-3"], "--dt"),
    (["--dt", "0"], "--dt"),
    (["--dt", "nan"], "--dt"),
    (["--dt", "abc"], "--dt"),
    (["--t-final", "-5"], "--t-final"),
    (["--t-final", "1.0005", "--dt", "1e-3"], "multiple"),
    (["--dtype", "float16"], "dtype"),
    (["--bogus"], "bogus"),
    ([], "--out"),
])
def test_bad_options_exit_2_with_one_line(tmp_path, capsys, argv, word):
    out = tmp_path / "never"
    args = argv if argv == [] else ["--out", str(out), *argv]
    assert paper.main(args) == 2
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1, cap.err
    assert word in lines[0] and "Traceback" not in cap.err
    assert not out.exists()  # nothing is created on bad usage


def test_help_exits_0(capsys):
    assert paper.main(["--help"]) == 0
    assert "--t-final" in capsys.readouterr().out


def test_generic_plot_helpers(tmp_path):
    from spacejax import plots

    fig = plots.plot_histograms({"a": [1.0, 2.0, np.inf, 2.5], "b": np.arange(5.0)},
                                xlabel="RMS error [rad]")
    assert plots.save_figure(fig, tmp_path / "h" / "hist.png").stat().st_size > 0
    Z = np.array([[1.0, 2.0, np.nan], [0.5, 3.0, 4.0]])
    fig = plots.plot_heatmap([1, 2, 4], [0.1, 0.2], Z, log=True, mark=(2, 0.1), annotate=True,
                             xlabel="k11", ylabel="Gamma", zlabel="cost")
    plots.save_figure(fig, tmp_path / "heat.png")
    fig = plots.plot_loss_curve([{"step": i, "loss": 1.0 / (i + 1), "val": 2.0 / (i + 1)}
                                 for i in range(10)])
    plots.save_figure(fig, tmp_path / "loss.png")
    with pytest.raises(ValueError):
        plots.plot_heatmap([1, 2], [1, 2, 3], np.zeros((2, 2)))


@pytest.mark.slow  # one short CLI run (three rollout compilations)
def test_trajectory_plot_method(tmp_path, short_run):
    import spacejax as sj
    from spacejax import plots

    # same static configuration as the CLI run above, so the compiled rollout is reused
    fault = sj.step_fault((5.0, 8.0))
    traj = sj.simulate(sj.paper_robot(), sj.smftc(), fault, t_final=12.0, dt=4e-3,
                       decimate=10, window=5.0)
    fig = traj.plot(label="short run")
    assert len(fig.axes) == 4
    plots.save_figure(fig, tmp_path / "traj.png")
    assert plots.fault_onsets(trajs=traj) == [(pytest.approx(5.0, abs=0.05), 0),
                                               (pytest.approx(8.0, abs=0.05), 1)]
    assert plots.fault_onsets(fault) == [(5.0, 0), (8.0, 1)]
    fig = plots.plot_tracking({"a": traj}, fault, error_scale="log")
    assert len(fig.axes) == 4
