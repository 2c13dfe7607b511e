"""ClassKnnPolicy: `forward` is CLASS pretraining, `select_action` is kNN retrieval over the bank.

The policy composes the stages and holds no math of its own: pairs (the DTW cache, looked up by the
batch's frame `index`) -> loss (soft InfoNCE) on the encoder; the EMA encoder -> bank -> retrieval.
"""

# No `from __future__ import annotations`: generic LeRobot code reads `__init__`'s `config` annotation at
# runtime (issubclass), so it must be the class itself, not a string.
import copy
import importlib.metadata
import logging
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from draccus.utils import DecodingError
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors.torch import load_file
from torch import Tensor

from ...atomic import write_json
from ...data import DatasetActions, check_video_files, load_dataset_pairs, pair_inputs
from ...encoder import EmaCopy, ObservationEncoder, training_autocast
from ...encoder_io import load_encoder_weights
from ...heldout import HELDOUT_FILE, CheckpointHeldout, log_heldout_report
from ...loss import FeatureMemory, soft_info_nce
from ...pairs.lookup import PairLookup
from ...retrieval import FaissBankIndex, knn_action_chunk
from .configuration_class_knn import ClassKnnConfig

logger = logging.getLogger(__name__)


@contextmanager
def checkpoint_config_errors(path: Any) -> Iterator[None]:
    """Turn draccus' 'fields X are not valid' on a checkpoint's config.json into what to do about it."""
    try:
        yield
    except DecodingError as err:
        try:
            installed = importlib.metadata.version("lerobot_policy_class")
        except importlib.metadata.PackageNotFoundError:
            installed = "unknown"
        raise ValueError(
            f"Cannot read the config.json of {path}: {err}. It was written by a newer lerobot_policy_class (or "
            f"lerobot) than the one installed ({installed}), or edited by hand. Upgrade with "
            "`pip install -U lerobot_policy_class lerobot`, or remove the unknown field(s) from config.json."
        ) from err


BANK_KEYS = ("bank_keys", "bank_chunks", "bank_built")


class ClassKnnPolicy(PreTrainedPolicy):
    config_class = ClassKnnConfig
    name = "class_knn"

    def __init__(
        self,
        config: ClassKnnConfig,
        dataset_stats: dict[str, dict[str, Tensor]] | None = None,
        dataset_meta: Any | None = None,
        **kwargs: Any,
    ):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self._dataset_meta = dataset_meta
        self._dataset_stats = (
            dataset_stats if dataset_stats is not None else getattr(dataset_meta, "stats", None)
        )
        self.encoder = ObservationEncoder(config)
        if config.encoder_path:
            load_encoder_weights(self.encoder, config.encoder_path, config, self._dataset_stats)
        self.ema = EmaCopy(self.encoder, config.ema_power, config.ema_max_decay) if config.use_ema else None

        if dataset_meta is not None:
            config.bank_size = int(dataset_meta.total_frames)
        n, t, a = config.bank_size, config.chunk_size, config.action_dim
        self.register_buffer("bank_keys", torch.zeros(n, config.key_dim))
        self.register_buffer("bank_chunks", torch.zeros(n, t, a))
        self.register_buffer("bank_built", torch.zeros((), dtype=torch.bool))
        if config.relative_actions:  # saved with the weights: acting needs it, and has no dataset stats
            self.register_buffer("state_to_action", self._state_to_action_scale())
        self._bank_stale = True  # set by every optimizer step, cleared by refresh_bank()
        self._index: FaissBankIndex | None = None  # built lazily over the bank when retrieval_index="faiss"

        self._frames: DatasetActions | None = None
        self._lookup: PairLookup | None = None
        # Detached features of the last batches, extra candidates of the loss (pair_memory_size > 0).
        self._memory = FeatureMemory(config.pair_memory_size) if config.pair_memory_size else None
        if dataset_meta is not None:
            self._prepare_pairs(dataset_meta)
        # Held-out retrieval metric (training only): the encoder's starting weights, for the untrained figure,
        # and the report of each checkpoint, centred on the tau_nn the run starts from (even after
        # `tau_nn_from_heldout` has set config.tau_nn to a checkpoint's best).
        self._initial_encoder_state: dict[str, Tensor] | None = None
        self._heldout: CheckpointHeldout | None = None
        if dataset_meta is not None and config.heldout_fraction > 0:
            self._initial_encoder_state = {
                k: v.detach().cpu().clone() for k, v in self.encoder.state_dict().items()
            }
            self._heldout = CheckpointHeldout(
                self._frames.episode_index,
                self._frames.index,
                k=config.k_nn,
                tau_nn=config.tau_nn,
                holdout_fraction=config.heldout_fraction,
            )
        self.reset()

    def _state_to_action_scale(self, stats: dict[str, dict[str, Any]] | None = None) -> Tensor:
        """(A,) normalised-state -> normalised-action displacement factor (ones until stats are known)."""
        cfg, stats = self.config, stats if stats is not None else self._dataset_stats
        if stats is None:
            return torch.ones(cfg.action_dim)  # a checkpoint being loaded: its saved buffer replaces this
        from ...bank import state_to_action_scale

        return state_to_action_scale(stats, cfg.normalization_mapping, cfg.state_dim, cfg.action_dim)

    def set_relative_actions(self, relative: bool, stats: dict[str, dict[str, Any]]) -> None:
        """Switch the bank between absolute chunks and chunks relative to each frame's state, without
        retraining: the chunk mode is an acting choice, the encoder is the same. `stats` are those the
        preprocessor normalises with (a checkpoint's own). The bank is stale until `refresh_bank`."""
        self.config.relative_actions = relative
        self.config.validate_features()
        if relative:
            self.register_buffer("state_to_action", self._state_to_action_scale(stats).to(self.bank_chunks))
        elif "state_to_action" in self._buffers:
            del self._buffers["state_to_action"]
        self.bank_built = torch.zeros((), dtype=torch.bool, device=self.bank_built.device)
        self._bank_stale, self._index = True, None

    def state_anchor(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, 1, A) what `relative_actions` subtracts from a frame's chunk: its normalised state, in action units."""
        state = batch[OBS_STATE][..., : self.config.action_dim]
        return (state * self.state_to_action.to(state)).unsqueeze(1)

    def bank_chunk(self, batch: dict[str, Tensor]) -> Tensor:
        """The bank row of a preprocessed batch: its normalised chunk, relative to its state if configured."""
        if self.config.relative_actions:
            return batch[ACTION] - self.state_anchor(batch).to(batch[ACTION])
        return batch[ACTION]

    # ----------------------------------------------------------------------------------------- pairs
    def _prepare_pairs(self, meta: Any) -> None:
        """The training dataset's positives: the exact cache, or the online mode's sampled statistics."""
        check_video_files(meta)  # a truncated video is named now, not by a DataLoader worker mid-training
        if self.config.pair_mode == "online":
            from ...pairs.online import OnlinePairs

            self._frames, actions, scale = pair_inputs(self.config, meta, self._dataset_stats)
            self._online = OnlinePairs.from_sample(
                actions,
                self._frames.episode_index,
                horizon=self.config.dtw_horizon,
                quantile=self.config.pair_quantile,
                scale=scale,
                sample_size=self.config.online_sample_size,
            )
            return
        self._frames, pairs = load_dataset_pairs(self.config, meta, self._dataset_stats)
        self._lookup = PairLookup(pairs)

    def batch_weights(self, batch: dict[str, Tensor], rows: np.ndarray | None = None) -> Tensor:
        """(B, B) soft positive weights of the batch, from the cache via the batch's frame `index` (or its
        cache `rows`, where the caller has them already)."""
        online = self.config.pair_mode == "online"
        if self._frames is None or (getattr(self, "_online", None) if online else self._lookup) is None:
            raise RuntimeError(
                f"This policy was not built on a dataset, so it has no positives (pair_mode={self.config.pair_mode!r}"
                f": {'no online DTW statistics' if online else 'no pair cache'}): CLASS pretraining needs "
                "`make_policy(cfg, ds_meta=...)` (as lerobot-train does)."
            )
        if online:
            return self._online.weights(batch[ACTION]).to(batch[ACTION].device)
        rows = self.batch_rows(batch) if rows is None else rows
        return torch.from_numpy(self._lookup.weights(rows)).to(batch["index"].device)

    def batch_rows(self, batch: dict[str, Tensor]) -> np.ndarray:
        """The pair cache's frame rows of the batch, from its frame `index`."""
        if "index" not in batch:
            raise KeyError("CLASS pretraining needs the batch's frame 'index' (LeRobotDataset provides it).")
        return self._frames.rows(batch["index"].detach().cpu().numpy().reshape(-1))

    @property
    def memory(self) -> FeatureMemory | None:
        """The loss's memory of earlier training frames (None when pair_memory_size is 0)."""
        return self._memory

    def memory_terms(self, rows: np.ndarray, device: torch.device) -> dict[str, Tensor]:
        """soft_info_nce's memory arguments for a batch's frame rows: the remembered frames' features, their
        weights to the batch and where a remembered frame is the anchor's own."""
        remembered = self._memory.rows.numpy()
        return {
            "memory": self._memory.features.to(device),
            "memory_w": torch.from_numpy(self._lookup.weights(rows, remembered)).to(device),
            "memory_self": torch.from_numpy(rows[:, None] == remembered[None, :]).to(device),
        }

    # -------------------------------------------------------------------------------------- training
    def get_optim_params(self) -> list[torch.nn.Parameter]:
        return [p for p in self.encoder.parameters() if p.requires_grad]

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        device = next(self.encoder.parameters()).device
        use_memory = self._memory is not None and self.training
        rows = self.batch_rows(batch) if use_memory else None
        w = self.batch_weights(batch, rows)
        memory = self.memory_terms(rows, device) if use_memory and len(self._memory) else {}
        with training_autocast(self.config.train_bf16, device):  # bf16 where native (train_bf16)
            z = self.encoder(batch, augment=self.training)
        # The loss in fp32, also under lerobot-train's own autocast: logits are cosines / 0.05.
        with torch.autocast(device.type, enabled=False):
            loss, stats = soft_info_nce(z.float(), w, self.config.temperature, **memory)
        if use_memory:
            self._memory.push(z.detach().float(), torch.from_numpy(rows))
        return loss, {
            "contrastive_loss": float(loss.detach()),
            **stats,
            **(self._heldout.log_metrics if self._heldout else {}),
        }

    def update(self) -> None:
        """Called by lerobot-train after every optimizer step: EMA update; the bank is now stale."""
        if self.ema is not None:
            self.ema.update(self.encoder)
        self._bank_stale = True

    # ------------------------------------------------------------------------------------------ bank
    @property
    def acting_encoder(self) -> torch.nn.Module:
        return self.ema if self.ema is not None else self.encoder

    @torch.no_grad()
    def embed(self, batch: dict[str, Tensor], encoder: torch.nn.Module | None = None) -> Tensor:
        """(B, key_dim) L2-normalised query keys of a preprocessed batch (EMA encoder, no augmentation)."""
        z = (self.acting_encoder if encoder is None else encoder)(batch, augment=False)
        if self.config.image_features:
            z = F.normalize(z, dim=-1)
        parts = [z]
        if self.config.use_state_in_keys and self.config.state_dim:
            parts.append(batch[OBS_STATE].to(z.dtype))
        return F.normalize(torch.cat(parts, dim=-1), dim=-1)

    def refresh_bank(self, dataset=None, preprocessor=None, progress: bool = True) -> None:
        """Re-encode every frame of the training dataset (or `dataset`) into the bank."""
        from ...bank import bank_dataset, build_bank
        from .processor_class_knn import make_class_knn_pre_post_processors

        if dataset is None:
            if self._dataset_meta is None:
                raise RuntimeError("No dataset to build the bank from: pass one (see `lerobot-class bank`).")
            meta = self._dataset_meta
            dataset = bank_dataset(meta.repo_id, meta.root, self.config.chunk_size)
        if preprocessor is None:
            preprocessor, _ = make_class_knn_pre_post_processors(self.config, self._dataset_stats)
        device = self.bank_keys.device
        was_training = self.training
        self.eval()
        try:
            keys, chunks = build_bank(
                self.embed,
                dataset,
                preprocessor,
                batch_size=self.config.bank_batch_size,
                num_workers=self.config.bank_num_workers,
                progress=progress,
                chunk_of=self.bank_chunk,
            )
        finally:
            self.train(was_training)
        self.config.bank_size = len(keys)
        self.bank_keys = keys.to(device)
        self.bank_chunks = chunks.to(device)
        self.bank_built = torch.ones((), dtype=torch.bool, device=device)
        self._bank_stale = False
        self._index = None

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        # Every checkpoint lerobot-train writes is directly evaluable: the bank is re-encoded first.
        if self._dataset_meta is not None and (self._bank_stale or not bool(self.bank_built)):
            self.refresh_bank()
            if state_dict is not None:
                state_dict = {**state_dict, **{k: getattr(self, k) for k in BANK_KEYS}}
        report = self._heldout_metric()
        if report is not None:
            if self.config.tau_nn_from_heldout:
                self._select_tau_nn(report)  # before config.json is written: the checkpoint acts with it
            log_heldout_report(report)
        super()._save_pretrained(save_directory, state_dict=state_dict)
        if report is not None:
            write_json(Path(save_directory) / HELDOUT_FILE, report)

    # ------------------------------------------------------------------------------ learning signal
    def _heldout_metric(self) -> dict[str, Any] | None:
        """Held-out kNN chunk error of the bank just re-encoded and of the untrained encoder (None if off).

        The trained figure and its temperature sweep cost one similarity search; the untrained one an extra
        encoding pass, once (heldout.CheckpointHeldout)."""
        if self._heldout is None:
            return None  # built for acting (from_pretrained), or the metric is off
        return self._heldout.report(
            self.bank_keys,
            self.bank_chunks,
            self._untrained_bank_keys,
            ema_step=int(self.ema.step) if self.ema is not None else None,
        )

    def _select_tau_nn(self, report: dict[str, Any]) -> None:
        """config.tau_nn := the sweep's temperature with the lowest held-out chunk error (validation, as the
        paper chooses tau_nn per task); the report records the choice."""
        best = report["tau_nn_sweep"]["best_tau_nn"]
        self.config.tau_nn = best
        report["tau_nn_selected"] = best

    @torch.no_grad()
    def _untrained_bank_keys(self) -> Tensor:
        """Bank keys of the training dataset under the encoder's starting weights (no RNG consumed)."""
        if self._initial_encoder_state is None:
            raise RuntimeError("The untrained encoder's weights were not kept (policy not built to train).")
        acting = self.acting_encoder.module if self.ema is not None else self.acting_encoder
        unchanged = all(
            torch.equal(v.cpu(), self._initial_encoder_state[k]) for k, v in acting.state_dict().items()
        )
        if unchanged and not self._bank_stale:
            return self.bank_keys  # no training happened yet: the bank already is the untrained encoding
        from ...bank import bank_dataset, build_bank
        from .processor_class_knn import make_class_knn_pre_post_processors

        encoder = copy.deepcopy(self.encoder).requires_grad_(False).eval()
        for p in encoder.parameters():
            p.grad = None
        encoder.load_state_dict(self._initial_encoder_state)
        meta = self._dataset_meta
        dataset = bank_dataset(meta.repo_id, meta.root, self.config.chunk_size)
        preprocessor, _ = make_class_knn_pre_post_processors(self.config, self._dataset_stats)
        keys, _ = build_bank(
            lambda batch: self.embed(batch, encoder=encoder),
            dataset,
            preprocessor,
            batch_size=self.config.bank_batch_size,
            num_workers=self.config.bank_num_workers,
            progress=False,
        )
        return keys.to(self.bank_keys.device)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """Load weights; a bank of another size (a new training dataset) is dropped, to be rebuilt."""
        state = load_file(model_file, device="cpu")
        own = model.state_dict()
        if state.get("bank_keys") is not None and state["bank_keys"].shape != own["bank_keys"].shape:
            logger.info(
                "Checkpoint bank has %d rows, this dataset %d: it will be rebuilt.",
                state["bank_keys"].shape[0],
                own["bank_keys"].shape[0],
            )
            for k in BANK_KEYS:
                state.pop(k, None)
        missing, unexpected = model.load_state_dict(state, strict=strict)
        if missing or unexpected:
            logger.warning("Missing keys: %s; unexpected keys: %s", missing, unexpected)
        model.to(map_location)
        model._bank_stale = not bool(model.bank_built)
        return model

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, require_bank: bool = False, **kwargs):
        """Load a checkpoint, with or without a bank (acting checks it); `require_bank=True` checks now."""
        with checkpoint_config_errors(pretrained_name_or_path):
            policy = super().from_pretrained(pretrained_name_or_path, **kwargs)
        policy._source = str(pretrained_name_or_path)
        if require_bank:
            policy.check_bank()
        return policy

    def check_bank(self, source: str | None = None) -> None:
        """Acting needs a built, non-empty bank: a clear error naming `lerobot-class bank` otherwise."""
        source = source or getattr(self, "_source", None)
        rebuild = (
            f"Build it with `lerobot-class bank --policy.path={source or '<checkpoint>'} "
            "--dataset.repo_id=<training dataset> [--dataset.root=<its folder>]`."
        )
        name = source or "This class_knn policy"
        if self.config.bank_size == 0 or self.bank_keys.shape[0] == 0:
            raise ValueError(f"{name} has an empty kNN bank (bank_size=0), so it cannot act. {rebuild}")
        if not bool(self.bank_built):
            raise ValueError(
                f"{name} has no kNN bank in its weights (missing or never built), so it cannot act. {rebuild}"
            )

    # ---------------------------------------------------------------------------------------- acting
    def reset(self) -> None:
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    def _check_cameras(self, batch: dict[str, Tensor]) -> None:
        expected = set(self.config.image_features)
        provided = {k for k in batch if k.startswith("observation.image")}
        if not expected.issubset(provided):
            raise ValueError(
                f"Camera keys differ from training: the policy was trained on {sorted(expected)}, the "
                f"observation provides {sorted(provided)}. Rename them (--rename_map) or rebuild the bank "
                "on matching data."
            )

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """(B, chunk_size, A) normalised actions: kNN retrieval of the query's nearest bank frames."""
        self._check_cameras(batch)
        if self._dataset_meta is not None and self._bank_stale:
            self.refresh_bank(progress=False)  # acting during training (e.g. lerobot-train's env eval)
        self.check_bank()
        query = self.embed(batch)
        if self.config.retrieval_index == "faiss":
            if self._index is None:
                self._index = FaissBankIndex(self.bank_keys, nprobe=self.config.retrieval_nprobe)
            chunk = self._index.action_chunk(query, self.bank_chunks, self.config.k_nn, self.config.tau_nn)
        else:
            chunk = knn_action_chunk(
                query, self.bank_keys, self.bank_chunks, self.config.k_nn, self.config.tau_nn
            )
        if self.config.relative_actions:  # absolute before the queue: each tick unnormalises as LeRobot does
            chunk = chunk + self.state_anchor(batch).to(chunk)
        return chunk

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        if len(self._action_queue) == 0:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """The card lerobot-train pushes: pip line, citation, CLASS settings; built offline."""
        from ...hub import class_model_card, policy_card_loading

        steps = getattr(cfg, "steps", None)
        return class_model_card(
            model_type, self.config, dataset_repo_id, steps, policy_card_loading(model_type), tags
        )
