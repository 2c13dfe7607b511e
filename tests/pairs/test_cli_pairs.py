"""`lerobot-class pairs` on a recorded dataset: single build, --check, and sharded build + merge."""

from __future__ import annotations

import numpy as np

from lerobot_class.cli import main
from lerobot_class.pairs.cache import read_pairs


def test_pairs_command_single_sharded_and_check(pusht_dataset, tmp_path, capsys):
    repo_id, root = pusht_dataset
    base = [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        "--policy.pair_quantile=0.05",
        "--policy.dtw_horizon=8",
    ]
    single_dir, sharded_dir = tmp_path / "single", tmp_path / "sharded"
    assert (
        main(["pairs", *base, "--check=true", f"--policy.pair_cache_dir={single_dir}"]) == 1
    )  # nothing built yet
    assert main(["pairs", *base, f"--policy.pair_cache_dir={single_dir}"]) == 0
    assert main(["pairs", *base, "--check=true", f"--policy.pair_cache_dir={single_dir}"]) == 0
    assert "valid" in capsys.readouterr().out
    for k in range(3):
        assert (
            main(
                [
                    "pairs",
                    *base,
                    f"--policy.pair_cache_dir={sharded_dir}",
                    "--num_shards=3",
                    f"--shard_index={k}",
                ]
            )
            == 0
        )
    assert (
        main(["pairs", *base, f"--policy.pair_cache_dir={sharded_dir}", "--num_shards=3", "--merge=true"])
        == 0
    )
    single, _ = read_pairs(next(single_dir.glob("*.npz")))
    merged, _ = read_pairs(next(sharded_dir.glob("*.npz")))
    for name in ("i", "j", "distance", "weight"):
        np.testing.assert_array_equal(getattr(merged, name), getattr(single, name))


def test_approximate_mode_from_the_cli_and_the_policy(pusht_dataset, pusht_meta, tmp_path, capsys):
    """`--policy.pair_mode=approximate` reaches the approximate engine from `lerobot-class pairs` and from the
    policy config: its own cache file (never standing in for the exact one), its recall logged and stored; on
    72 frames the candidates cover every positive, so the set equals the exact one."""
    from conftest import tiny_config

    from lerobot_class.data import load_dataset_pairs, pair_cache_path
    from lerobot_class.pairs.cache import read_stats

    repo_id, root = pusht_dataset
    common = [f"--dataset.repo_id={repo_id}", f"--dataset.root={root}", "--policy.pair_quantile=0.05",
              f"--policy.pair_cache_dir={tmp_path}"]  # fmt: skip
    assert main(["pairs", *common]) == 0
    assert main(["pairs", *common, "--policy.pair_mode=approximate"]) == 0
    out = capsys.readouterr().out
    assert "recall 1.0000" in out, out
    exact_file, approx_file = sorted(tmp_path.glob("*.npz"))[::-1]  # "...-approximate.npz" sorts first
    assert approx_file.name.endswith("-approximate.npz") and not exact_file.name.endswith("-approximate.npz")
    assert read_stats(approx_file)["recall"] == 1.0
    exact, _ = read_pairs(exact_file)
    approx, _ = read_pairs(approx_file)
    for name in ("i", "j", "distance", "weight"):
        np.testing.assert_array_equal(getattr(approx, name), getattr(exact, name))

    cfg = tiny_config(pusht_meta, pair_mode="approximate", pair_quantile=0.05, pair_cache_dir=str(tmp_path))
    assert pair_cache_path(cfg, root) == approx_file
    _, from_policy = load_dataset_pairs(cfg, pusht_meta, progress=False)  # reads the approximate cache
    np.testing.assert_array_equal(from_policy.i, approx.i)
