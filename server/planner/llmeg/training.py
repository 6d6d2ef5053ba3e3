"""Training LLMEG on planning samples: BCE over (subtask, vertex) and (request, vertex) targets.

Defaults are the paper's (AdamW, betas (0.9, 0.95), weight decay 0.001, batch 64) except the learning
rate: at the paper's 1e-4 the model reached 1 % validation accuracy on UltraTool after 10 epochs, at
1e-3 it reached 24 % after 8 and 64 % after 40. Two targets are learnt together:
- per subtask, one-hot on its tool, where the sample's subtasks align with its tools (subtask i asks
  for tool i; most samples do);
- per request, multi-hot on its tool set through the max over subtasks, which also teaches samples
  whose subtasks do not align.
The epoch kept is the one with the best validation accuracy at its own calibrated threshold, and that
threshold ships in the checkpoint.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch.nn import functional as F
from tqdm.auto import tqdm

from server.planner.llmeg.checkpoint import PlannerCheckpoint, graph_fingerprint
from server.planner.llmeg.features import CachedFeatures
from server.planner.llmeg.model import LLMEG, Interaction, LLMEGConfig, graph_edge_index, request_logits
from server.planner.llmeg.retrieval import RetrievalPrior
from server.planner.llmeg.selector import step_inputs, vertex_inputs
from server.planner.samples import PlanSample
from shared.api_graph import ApiGraph

#: Thresholds tried when calibrating; a coarse grid is enough, accuracy is flat near the optimum.
THRESHOLD_GRID = (*(round(float(x), 2) for x in np.arange(0.05, 0.96, 0.05)), 0.99, 1.01)


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 60
    lr: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 1e-3
    batch_size: int = 64
    seed: int = 0
    #: Epochs without a better validation accuracy before stopping.
    patience: int = 12
    #: Optimiser steps before early stopping may end a run. A small training set (TMDB's CV folds: 73
    #: samples, two batches an epoch) otherwise stops after ~26 steps, long before it has learnt anything
    #: (300 and 1,500 gave the same TMDB figures);
    #: epochs are extended until this many steps have run.
    min_updates: int = 300
    masked_steps: bool = True
    directed: bool = False
    interaction: Interaction = "concat+product"
    hidden: int = 256
    dropout: float = 0.1
    #: Add the nearest-training-subtask vote to the logits with a learnt scale (LLMEGConfig.retrieval_prior).
    #: Each training sample's vote leaves its own subtasks out, so the scale learnt is the test-time one.
    retrieval: bool = False


@dataclass
class EncodedSamples:
    """Packed tensors for B requests with T subtasks in all (no padding) over N vertices."""

    steps: torch.Tensor  # (T, D) e_w of every subtask
    owner: torch.Tensor  # (T,) the request each subtask belongs to
    step_target: torch.Tensor  # (T,) vertex index of the subtask's tool, -1 where not aligned
    set_target: torch.Tensor  # (B, N) multi-hot tool set
    offsets: torch.Tensor  # (B + 1,) where each request's subtasks start in the packed rows
    retrieval: torch.Tensor | None = None  # (T, N) log p_ret of every vertex per subtask, when used

    def __len__(self) -> int:
        return self.set_target.shape[0]

    def batch(self, index: torch.Tensor) -> EncodedSamples:
        rows = torch.cat([torch.arange(int(self.offsets[i]), int(self.offsets[i + 1])) for i in index.tolist()])
        counts = (self.offsets[index + 1] - self.offsets[index])
        owner = torch.repeat_interleave(torch.arange(len(index)), counts)
        offsets = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
        retrieval = None if self.retrieval is None else self.retrieval[rows]
        return EncodedSamples(self.steps[rows], owner, self.step_target[rows], self.set_target[index], offsets,
                              retrieval)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def encode_samples(features: CachedFeatures, graph: ApiGraph, samples: Sequence[PlanSample],
                   masked: bool, subtasks: Callable[[PlanSample], Sequence[str]] | None = None,
                   retrieval: RetrievalPrior | None = None, leave_own_out: bool = False) -> EncodedSamples:
    """Embed every sample's subtasks (and request) once; the cache makes repeats free.

    ``retrieval``: also the vote of its memory per subtask; ``leave_own_out`` when ``samples`` are the
    ones the memory was built from (in the same order), so no subtask votes for itself.
    """
    index = {n: i for i, n in enumerate(graph.names())}
    pick = subtasks or (lambda s: s.subtasks(masked))
    texts = sorted({t for s in samples for t in (*pick(s), s.request)})
    features.encode(texts)  # one batched pass over everything missing from the cache
    rows, owners, targets = [], [], []
    set_target = torch.zeros(len(samples), len(index))
    for b, sample in enumerate(samples):
        steps = list(pick(sample)) or [sample.request]
        rows.append(step_inputs(features, sample.request, steps))
        owners.append(torch.full((len(steps),), b, dtype=torch.long))
        known = [index[n] for n in sample.nodes if n in index]
        set_target[b, known] = 1.0
        aligned = len(steps) == len(sample.nodes) == len(known)
        targets.append(torch.tensor(known) if aligned else torch.full((len(steps),), -1, dtype=torch.long))
    counts = torch.tensor([r.shape[0] for r in rows])
    offsets = torch.cat([torch.zeros(1, dtype=torch.long), counts.cumsum(0)])
    owner = torch.cat(owners)
    votes = None
    if retrieval is not None:
        texts = [t for s in samples for t in (list(pick(s)) or [s.request])]
        votes = retrieval.log_probs(retrieval.encode(features, texts), exclude=owner if leave_own_out else None)
    return EncodedSamples(torch.cat(rows), owner, torch.cat(targets).long(), set_target, offsets, votes)


def loss_fn(step_logits: torch.Tensor, data: EncodedSamples) -> torch.Tensor:
    aligned = data.step_target >= 0
    pooled = request_logits(step_logits, data.owner, len(data))
    loss = F.binary_cross_entropy_with_logits(pooled, data.set_target)
    if aligned.any():
        # Each aligned subtask asks for exactly one tool: a softmax over the vertices says so directly
        # and trains far faster than 260 independent sigmoids (val accuracy 0.15 vs ... after 16 epochs).
        loss = loss + F.cross_entropy(step_logits[aligned], data.step_target[aligned])
    return loss


def set_accuracy(data: EncodedSamples, step_probs: torch.Tensor, threshold: float) -> float:
    """Share of requests whose selected set (see :func:`select_vertices`) equals the true set."""
    chosen = torch.zeros_like(data.set_target, dtype=torch.bool)
    chosen[data.owner, step_probs.argmax(dim=1)] = True
    pooled = torch.zeros_like(data.set_target).scatter_reduce(
        0, data.owner.unsqueeze(-1).expand_as(step_probs), step_probs, "amax")
    chosen |= pooled >= threshold
    return float((chosen == data.set_target.bool()).all(dim=1).float().mean())


def calibrate_threshold(data: EncodedSamples, step_probs: torch.Tensor) -> tuple[float, float]:
    """(threshold, accuracy) maximising validation accuracy; ties go to the threshold nearest 0.5."""
    scored = [(set_accuracy(data, step_probs, t), -abs(t - 0.5), float(t)) for t in THRESHOLD_GRID]
    acc, _, threshold = max(scored)
    return threshold, acc


def predict_step_probs(model: LLMEG, x: torch.Tensor, edge_index: torch.Tensor, data: EncodedSamples,
                       batch_size: int = 1024) -> torch.Tensor:
    """(T, N) p(vertex | subtask) for every packed subtask row."""
    model.eval()
    with torch.inference_mode():
        vertices = model.vertex_embeddings(x, edge_index)
        return torch.cat([torch.sigmoid(model.step_logits(
            vertices, data.steps[i:i + batch_size],
            None if data.retrieval is None else data.retrieval[i:i + batch_size]))
            for i in range(0, data.steps.shape[0], batch_size)])


def train_llmeg(graph: ApiGraph, train: Sequence[PlanSample], val: Sequence[PlanSample], features: CachedFeatures,
                feature_source: str, cfg: TrainConfig | None = None, progress: bool = True,
                on_epoch: Callable[[int, dict], None] | None = None,
                init: PlannerCheckpoint | None = None) -> PlannerCheckpoint:
    """Train on ``train``, keep the epoch best on ``val`` and calibrate the threshold there.

    ``init``: start from another graph's trained weights (the network is graph-agnostic: it reads API
    texts, not API identities), so a small dataset fine-tunes a model that already knows how subtasks
    match API descriptions.
    """
    if not train:
        raise ValueError("no training samples")
    cfg = cfg or TrainConfig()
    seed_everything(cfg.seed)
    names = graph.names()
    index = {n: i for i, n in enumerate(names)}
    x = vertex_inputs(features, graph)
    prior = RetrievalPrior.from_samples(train, features, names, cfg.masked_steps) if cfg.retrieval else None
    train_data = encode_samples(features, graph, train, cfg.masked_steps, retrieval=prior, leave_own_out=True)
    val_data = encode_samples(features, graph, val or train, cfg.masked_steps, retrieval=prior,
                              leave_own_out=not val)
    config = LLMEGConfig(vertex_dim=x.shape[1], step_dim=train_data.steps.shape[-1], graph_hidden=cfg.hidden,
                         graph_dim=cfg.hidden, proj_dim=cfg.hidden, dropout=cfg.dropout,
                         directed=cfg.directed, interaction=cfg.interaction, retrieval_prior=cfg.retrieval)
    edge_index = graph_edge_index([(index[e.source], index[e.target]) for e in graph.edges], len(names),
                                  directed=cfg.directed)
    if init is not None:
        if init.config != config:
            raise ValueError(f"cannot initialise from a checkpoint of another shape: {init.config} vs {config}")
        config = init.config
    model = LLMEG(config)
    if init is not None:
        model.load_state_dict(init.state_dict)
    optimiser = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    generator = torch.Generator().manual_seed(cfg.seed)
    best: tuple[float, float, int, dict] | None = None
    history: list[dict] = []
    batches_per_epoch = math.ceil(len(train_data) / cfg.batch_size)
    epochs = max(cfg.epochs, math.ceil(cfg.min_updates / batches_per_epoch))
    bar = tqdm(range(epochs), desc="train planner", disable=not progress, unit="epoch")
    for epoch in bar:
        model.train()
        total, batches = 0.0, 0
        for batch_index in torch.randperm(len(train_data), generator=generator).split(cfg.batch_size):
            batch = train_data.batch(batch_index)
            loss = loss_fn(model(x, edge_index, batch.steps, batch.retrieval), batch)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total, batches = total + loss.item(), batches + 1
        threshold, val_acc = calibrate_threshold(val_data, predict_step_probs(model, x, edge_index, val_data))
        record = {"epoch": epoch + 1, "train_loss": round(total / max(batches, 1), 5),
                  "val_accuracy": round(val_acc, 4), "threshold": threshold}
        history.append(record)
        bar.set_postfix(loss=record["train_loss"], val_acc=record["val_accuracy"], tau=threshold)
        if on_epoch is not None:
            on_epoch(epoch + 1, record)
        if best is None or val_acc >= best[0]:  # ties: the later, better-trained epoch
            best = (val_acc, threshold, epoch + 1, {k: v.detach().clone() for k, v in model.state_dict().items()})
        elif epoch + 1 - best[2] >= cfg.patience and (epoch + 1) * batches_per_epoch >= cfg.min_updates:
            break
    assert best is not None
    val_acc, threshold, best_epoch, state = best
    metrics = {"best_epoch": best_epoch, "val_accuracy": round(val_acc, 4), "threshold": threshold,
               "n_train": len(train), "n_val": len(val), "train_config": asdict(cfg), "history": history}
    if "retrieval_scale" in state:
        metrics["retrieval_scale"] = round(float(state["retrieval_scale"]), 4)
    if not math.isfinite(val_acc):
        raise RuntimeError("training diverged")
    return PlannerCheckpoint(config=config, state_dict=state, features=feature_source, feature_name=features.name,
                             threshold=threshold, graph_id=graph.graph_id, graph_sha=graph_fingerprint(graph),
                             masked_steps=cfg.masked_steps, metrics=metrics)
