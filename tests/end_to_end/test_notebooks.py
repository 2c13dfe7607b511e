"""The example notebooks run top to bottom and produce their figures; the viz functions on synthetic data."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from lerobot_class import viz  # noqa: E402

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


# --------------------------------------------------------------------------------------- viz (fast)
def test_dtw_histogram():
    d = np.random.default_rng(0).gamma(2.0, 3.0, size=500)
    d[:3] = 0.0  # identical windows
    fig = viz.plot_dtw_histogram(d, threshold=float(np.quantile(d, 0.02)))
    assert isinstance(fig, plt.Figure) and len(fig.axes) == 1
    _, ax = plt.subplots()
    assert viz.plot_dtw_histogram(d, 1.0, ax=ax, log_x=False) is ax.figure


def test_positive_pairs():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(3, 96, 96, 3), dtype=np.uint8)
    chw = rng.random((3, 3, 96, 96), dtype=np.float32)  # (C, H, W) floats are accepted too
    wi, wj = rng.random((3, 16, 2)), rng.random((3, 16, 2))
    fig = viz.plot_positive_pairs(frames, chw, wi, wj, rng.random(3))
    assert len(fig.axes) == 3 * 3
    fig = viz.plot_positive_pairs(
        frames[:1], frames[:1], rng.random((1, 16, 14)), rng.random((1, 16, 14)), [0.1]
    )
    assert len(fig.axes) == 3
    with pytest.raises(ValueError):
        viz.plot_positive_pairs(frames, frames, wi, wj, rng.random(2))


def test_latent_trajectories():
    import torch

    rng = np.random.default_rng(0)
    episode = np.repeat(np.arange(5), 12)
    emb = {"CLASS": rng.normal(size=(60, 8)), "untrained": torch.randn(60, 8)}
    fig = viz.plot_latent_trajectories(emb, episode, max_episodes=3, seed=0)
    assert len(fig.axes) == 2
    assert len(viz.plot_latent_trajectories({"only": emb["CLASS"]}, episode).axes) == 1
    with pytest.raises(ValueError):
        viz.plot_latent_trajectories({"bad": emb["CLASS"][:10]}, episode)
    # All-equal features (a 1x1 feature map) would crash scikit-learn's t-SNE: a clear error instead.
    with pytest.raises(ValueError, match="all equal or not finite"):
        viz.plot_latent_trajectories({"constant": np.ones((60, 8))}, episode)


def test_nearest_neighbors():
    rng = np.random.default_rng(0)
    queries = rng.random((2, 3, 32, 32), dtype=np.float32)
    neighbors = rng.integers(0, 256, size=(2, 4, 32, 32, 3), dtype=np.uint8)
    fig = viz.plot_nearest_neighbors(queries, neighbors, rng.random((2, 4)), title="t")
    assert len(fig.axes) == 2 * (4 + 1)


def test_save_rollout_video_and_figure(tmp_path):
    frames = [np.full((64, 64, 3), i * 20, dtype=np.uint8) for i in range(8)]
    for name in ("roll.mp4", "roll.gif"):
        path = viz.save_rollout_video(frames, tmp_path / name, fps=10)
        assert path.exists() and path.stat().st_size > 0
    fig, _ = plt.subplots()
    png = viz.save_figure(fig, tmp_path / "figs", "x")
    assert png.name == "x.png" and png.stat().st_size > 0


# ------------------------------------------------------------------------ committed outputs (fast)
@pytest.mark.parametrize("name", ["quickstart.ipynb", "what_class_learns.ipynb"])
def test_notebooks_are_committed_with_their_outputs(name):
    """They read without running: every code cell ran, in order, and the figures are in the file."""
    import nbformat

    nb = nbformat.read(EXAMPLES / name, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    counts = [c.get("execution_count") for c in code]
    assert None not in counts and counts == sorted(counts), counts
    images = [o for c in code for o in c.get("outputs", []) if "image/png" in o.get("data", {})]
    errors = [o for c in code for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert images and not errors
    # What a reader sees holds no path of the machine that ran it and no library warning.
    texts = [
        o.get("text", "")
        if o.get("output_type") == "stream"
        else str(o.get("data", {}).get("text/plain", ""))
        for c in code
        for o in c.get("outputs", [])
    ]
    leaks = [t[:120] for t in texts if re.search(r"(^|[\s'\"(])/(tmp|work|root|home|Users)/", t)]
    warned = [t[:120] for t in texts if re.search(r"\w*Warning\b", t)]
    assert not leaks and not warned, (leaks, warned)


def test_quickstart_notebook_follows_the_quickstart_preset(monkeypatch):
    """The notebook's default (non-full-scale, non-tiny) sizes are `lerobot-class quickstart`'s preset."""
    import nbformat

    from lerobot_class.quickstart import PRESETS

    monkeypatch.delenv("CLASS_NOTEBOOK_TINY", raising=False)
    nb = nbformat.read(EXAMPLES / "quickstart.ipynb", as_version=4)
    params = next(c for c in nb.cells if "parameters" in c.metadata.get("tags", []))
    ns: dict = {}
    exec(params.source, ns)  # noqa: S102 (the repository's own notebook cell: plain assignments)
    preset = PRESETS["fetch_push"]
    flags = dict(a.removeprefix("--policy.").split("=", 1) for a in preset.policy_args)
    notebook = {
        "episodes": ns["NUM_EPISODES"], "steps": ns["TRAIN_STEPS"], "batch_size": ns["BATCH_SIZE"],
        "eval_episodes": ns["EVAL_EPISODES"], "resize_shape": list(ns["RESIZE"]),
        "resnet_stages": ns["RESNET_STAGES"], "k_nn": ns["K_NN"], "n_action_steps": ns["N_ACTION_STEPS"],
        "pair_quantile": ns["PAIR_QUANTILE"], "pair_memory_size": ns["PAIR_MEMORY"],
        "projection_dim": ns["PROJECTION"],
    }  # fmt: skip
    expected = {
        "episodes": preset.episodes, "steps": preset.steps, "batch_size": preset.batch_size,
        "eval_episodes": preset.eval_episodes, "resize_shape": json.loads(flags["resize_shape"]),
        "resnet_stages": int(flags["resnet_stages"]), "k_nn": int(flags["k_nn"]),
        "n_action_steps": int(flags["n_action_steps"]), "pair_quantile": float(flags["pair_quantile"]),
        "pair_memory_size": int(flags["pair_memory_size"]), "projection_dim": int(flags["projection_dim"]),
    }  # fmt: skip
    assert notebook == expected


# ---------------------------------------------------------------------------------- notebooks (slow)
def _execute(name: str, out_dir: Path) -> object:
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(EXAMPLES / name, as_version=4)
    params = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert params and "FULL_SCALE = False" in params[0].source, "first code cell holds the parameters"
    # CLASS_NOTEBOOK_TINY: the notebooks' smoke size (their committed outputs come from the default size)
    env = {
        "CLASS_NOTEBOOK_OUT": str(out_dir),
        "HF_HUB_OFFLINE": "1",
        "MUJOCO_GL": "egl",
        "CLASS_NOTEBOOK_TINY": "1",
    }
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # the kernel inherits the environment
    try:
        NotebookClient(
            nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(EXAMPLES.parent)}}
        ).execute()
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return nb


def _assert_pngs(out_dir: Path, names: list[str]) -> None:
    for n in names:
        png = out_dir / f"{n}.png"
        assert png.exists() and png.stat().st_size > 0, f"{png} was not produced"


@pytest.mark.slow
def test_quickstart_notebook(tmp_path):
    nb = _execute("quickstart.ipynb", tmp_path)
    _assert_pngs(tmp_path, ["loss"])
    assert (tmp_path / "rollout.mp4").stat().st_size > 0
    videos = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.get("output_type") == "display_data" and "<video" in str(o.get("data", {}).get("text/html", ""))
    ]
    assert videos, "the rollout video is displayed inline"


@pytest.mark.slow
def test_what_class_learns_notebook(tmp_path):
    _execute("what_class_learns.ipynb", tmp_path)
    _assert_pngs(
        tmp_path,
        [
            "dtw_histogram",
            "positive_pairs",
            "latent_trajectories",
            "nearest_neighbors_class",
            "nearest_neighbors_untrained",
        ],
    )
