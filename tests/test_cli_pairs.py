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
