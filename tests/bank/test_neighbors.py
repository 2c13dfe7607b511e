"""`lerobot-class neighbors`: the query rows, the neighbour search against a brute-force reference, the PNG."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_class.neighbors import nearest, query_rows


def test_query_rows_come_from_the_held_out_episodes_or_the_asked_frame():
    episodes = np.repeat(np.arange(10), 20)  # 10 episodes of 20 frames
    rows = query_rows(episodes, n_queries=4, holdout_fraction=0.1)
    assert len(rows) == 4 and set(episodes[rows]) == {9}  # the last 10 %: the held-out split
    assert rows[0] == 180 and rows[-1] == 199  # spread over the episode, first to last frame
    assert query_rows(episodes, 4, 0.1, episode=3, frame=7).tolist() == [67]
    assert set(episodes[query_rows(episodes, 3, 0.1, episode=5)]) == {5}
    with pytest.raises(ValueError, match="Episode 12 is not in the dataset"):
        query_rows(episodes, 4, 0.1, episode=12)
    with pytest.raises(ValueError, match="frames 0..19"):
        query_rows(episodes, 4, 0.1, episode=3, frame=20)
    with pytest.raises(ValueError, match="--frame needs --episode"):
        query_rows(episodes, 4, 0.1, frame=2)


def test_nearest_is_the_cosine_top_k_outside_the_queries_episodes():
    gen = torch.Generator().manual_seed(0)
    keys = torch.nn.functional.normalize(torch.randn(60, 8, generator=gen), dim=-1)
    episodes = np.repeat(np.arange(6), 10)
    queries = np.array([3, 55])
    found = nearest(keys, episodes, queries, k=5)
    bank = np.flatnonzero(~np.isin(episodes, [0, 5]))
    sims = keys.numpy()[queries] @ keys.numpy()[bank].T  # the reference: brute force in numpy
    expected = bank[np.argsort(-sims, axis=1)[:, :5]]
    np.testing.assert_array_equal(found.rows, expected)
    np.testing.assert_allclose(found.similarities, np.sort(sims, axis=1)[:, ::-1][:, :5], rtol=1e-5)
    assert not np.isin(episodes[found.rows], [0, 5]).any()  # a query never retrieves its own episode
    held_out = nearest(keys, episodes, queries, k=5, exclude=np.array([4]))
    assert not np.isin(episodes[held_out.rows], [0, 4, 5]).any()  # nor an excluded (held-out) one


def test_neighbors_png_from_a_checkpoint(trained, pusht_dataset, tmp_path):
    from PIL import Image

    from lerobot_class.cli import main

    _, _, _, _, ckpt = trained
    repo_id, root = pusht_dataset
    out = tmp_path / "grid.png"
    rc = main(["neighbors", f"--policy.path={ckpt}", f"--dataset.repo_id={repo_id}", f"--dataset.root={root}",
               "--n_queries=2", "--k=3", f"--output={out}"])  # fmt: skip
    assert rc == 0
    width, height = Image.open(out).size
    assert width > 2 * height  # one query column and 2 x 3 neighbour columns for two rows
    with pytest.raises(SystemExit, match="--policy.path is required"):
        main(["neighbors", f"--output={out}"])
    with pytest.raises(SystemExit, match="train_config.json is missing"):
        main(["neighbors", f"--policy.path={ckpt}", f"--output={out}"])
