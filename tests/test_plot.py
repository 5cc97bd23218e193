"""Tests of autopilot.plot: real PNG files, read back with matplotlib.image."""

import matplotlib.image as mpimg
import numpy as np
import pytest

from autopilot.errors import ConfigError, LogError
from autopilot.plot import REQUIRED_FIELDS, compare_figure, plot_compare, plot_run, run_figure

N = 7200  # a 60 s run at 120 Hz


def _frames(*, seed: int = 0, h_step: float = 100.0, n: int = N) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 120.0
    theta = 0.03 * np.exp(-0.2 * t) * np.sin(t)
    return {
        "t_s": t,
        "u_fps": 180.0 + 0.0 * t,
        "w_fps": 5.0 + 0.0 * t,
        "q_rad_s": np.gradient(theta, t),
        "theta_rad": theta,
        "h_ft": 5000.0 + h_step * (1.0 - np.exp(-t / 4.0)),
        "vt_fps": 180.0 + np.sin(t / 3.0),
        "alpha_rad": 0.03 + 0.0 * t,
        "elevator": 0.01 * np.cos(t),
        "throttle": 0.6 + 0.1 * np.tanh(t - 5.0),
        "h_ref_ft": np.full(n, 5000.0 + h_step),
        "vt_ref_fps": np.full(n, 180.0),
        "theta_hat_rad": theta + rng.normal(0.0, 0.002, n),
    }


def _read(path):
    img = mpimg.imread(path)
    assert img.dtype == np.float32 and img.ndim == 3
    return img


def test_plot_run_writes_a_non_blank_png_of_the_requested_size(tmp_path):
    p = plot_run(_frames(), title="altitude step", path=tmp_path / "run.png",
                 figsize_in=(8.0, 10.0), dpi=50)
    assert p == tmp_path / "run.png"
    assert p.stat().st_size > 10_000
    img = _read(p)
    assert img.shape[:2] == (500, 400)  # (height, width) = figsize * dpi
    rgb = img[..., :3]
    assert rgb.var() > 1e-3  # a blank white canvas has variance 0
    # Coloured line pixels exist (C0 blue is far from grey: blue channel >> red).
    assert np.count_nonzero(rgb[..., 2] - rgb[..., 0] > 0.3) > 500


def test_run_figure_draws_the_optional_estimate_only_when_present():
    f = _frames()
    fig = run_figure(f, title="x")
    labels = [[ln.get_label() for ln in ax.lines] for ax in fig.axes]
    assert labels[0] == ["vt", "vt ref"]
    assert labels[1] == ["h", "h ref"]
    assert labels[2] == ["theta", "theta estimate"]
    assert labels[3] == ["elevator"] and labels[4] == ["throttle"]
    # Pitch is drawn in degrees.
    np.testing.assert_allclose(fig.axes[2].lines[0].get_ydata(), np.degrees(f["theta_rad"]))
    est = f.pop("theta_hat_rad")
    fig = run_figure(f, title="x")
    assert [ln.get_label() for ln in fig.axes[2].lines] == ["theta"]
    # The log's topic names are accepted too (replay may flatten topics that way).
    f["/estimate/theta_rad"] = est
    f["/measurement/theta_rad"] = est + 0.01
    fig = run_figure(f, title="x")
    lines = fig.axes[2].lines
    assert [ln.get_label() for ln in lines] == ["theta", "theta measured", "theta estimate"]
    np.testing.assert_allclose(lines[1].get_ydata(), np.degrees(est + 0.01))


def test_missing_required_fields_raise_a_clear_error(tmp_path):
    f = _frames()
    del f["throttle"], f["h_ref_ft"]
    with pytest.raises(LogError, match=r"frames is missing field\(s\) \['h_ref_ft', 'throttle'\]"):
        plot_run(f, title="x", path=tmp_path / "run.png")
    assert not (tmp_path / "run.png").exists()


def test_unequal_lengths_and_bad_paths_raise(tmp_path):
    f = _frames(n=100)
    f["h_ft"] = f["h_ft"][:-1]
    with pytest.raises(LogError, match=r"must have 100 samples like t_s; found \{'h_ft': 99\}"):
        run_figure(f, title="x")
    # A missing folder is made (the README's first command plots into runs/); one that cannot
    # be made, under a file, is one error.
    assert plot_run(_frames(n=100), title="x", path=tmp_path / "no" / "run.png").exists()
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match=r"cannot make folder"):
        plot_run(_frames(n=100), title="x", path=tmp_path / "afile" / "run.png")
    with pytest.raises(ConfigError, match=r"must end in .png"):
        plot_run(_frames(n=100), title="x", path=tmp_path / "run.pdf")


def test_plot_compare_overlays_runs(tmp_path):
    a, b = _frames(seed=1), _frames(seed=2, h_step=80.0)
    p = plot_compare([a, b], labels=["LQR + fuzzy-PID", "fuzzy-PID"],
                     path=tmp_path / "cmp.png", dpi=40)
    img = _read(p)
    assert img.shape[:2] == (520, 320)   # 8 x 13 in at 40 dpi: seven panels since issue 9
    assert img[..., :3].var() > 1e-3
    fig = compare_figure([a, b], labels=["A", "B"])
    alt = fig.axes[1]
    # One line per run plus one per distinct reference (the two altitude targets differ).
    assert len(alt.lines) == 4
    spd = fig.axes[0]
    assert len(spd.lines) == 3  # the airspeed reference is shared: drawn once
    legend = [t.get_text() for t in spd.get_legend().get_texts()]
    assert legend == ["A", "reference", "B"]


def test_plot_compare_checks_its_inputs(tmp_path):
    a = _frames(n=100)
    with pytest.raises(ConfigError, match=r"labels has 1 entries for 2 runs"):
        plot_compare([a, a], labels=["a"], path=tmp_path / "c.png")
    with pytest.raises(ConfigError, match=r"at least one run"):
        plot_compare([], labels=[], path=tmp_path / "c.png")
    b = dict(a)
    del b["vt_fps"]
    with pytest.raises(LogError, match=r"run 'b' is missing field\(s\) \['vt_fps'\]"):
        plot_compare([a, b], labels=["a", "b"], path=tmp_path / "c.png")


def test_required_fields_are_the_paper_panels():
    assert set(REQUIRED_FIELDS) == {
        "t_s", "vt_fps", "vt_ref_fps", "h_ft", "h_ref_ft", "theta_rad", "elevator", "throttle",
    }
