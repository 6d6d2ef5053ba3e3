"""LLMEG trains, beats its untrained self, round-trips through a checkpoint and refuses a foreign graph.

Uses the real sentence encoder (all-MiniLM-L6-v2 from its wheel) and a slice of the Instruction Set,
so it runs in seconds without the LLM.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from server.planner.llmeg.checkpoint import CheckpointError, PlannerCheckpoint
from server.planner.llmeg.features import build_features
from server.planner.llmeg.model import LLMEG, LLMEGConfig, graph_edge_index, request_logits
from server.planner.llmeg.selector import GraphSelector, select_vertices
from server.planner.llmeg.training import TrainConfig, encode_samples, seed_everything, set_accuracy, train_llmeg
from server.planner.samples import load_instruction_set
from server.train.planner import SHIPPED, selection_accuracy
from shared.api_graph import ApiGraph, ApiSpec
from tests.conftest import REPO_ROOT


@pytest.fixture(scope="module")
def features(tmp_path_factory: pytest.TempPathFactory):
    return build_features("minilm", None, tmp_path_factory.mktemp("features"))


@pytest.fixture(scope="module")
def dataset(ultrasound_graph: ApiGraph):
    return load_instruction_set(REPO_ROOT / "data" / "instructions" / "instruction_set.jsonl", ultrasound_graph)


@pytest.fixture(scope="module")
def trained(dataset, features) -> PlannerCheckpoint:
    train = dataset.take(dataset.train_ids[:400])
    val = dataset.take(dataset.val_ids[:100])
    return train_llmeg(dataset.graph, train, val, features, "minilm", TrainConfig(epochs=6, patience=6), progress=False)


def test_trained_model_beats_untrained_on_held_out_slice(dataset, features, trained) -> None:
    held_out = dataset.take(dataset.test_ids[:200])
    seed_everything(0)
    untrained = LLMEG(trained.config).eval()
    before = selection_accuracy(trained, dataset.graph, held_out, features, untrained)
    after = selection_accuracy(trained, dataset.graph, held_out, features)
    # The untrained network still has the text-similarity prior (each subtask's most similar API), so
    # it is no strawman; training must add at least 20 points on top of it.
    assert after >= 0.9, after
    assert after > before + 0.2, (before, after)


def test_checkpoint_round_trip_gives_identical_probabilities(tmp_path: Path, dataset, features, trained) -> None:
    path = tmp_path / "p.pt"
    trained.save(path)
    loaded = PlannerCheckpoint.load(path)
    assert loaded.threshold == trained.threshold and loaded.config == trained.config
    samples = dataset.take(dataset.test_ids[:20])
    data = encode_samples(features, dataset.graph, samples, True)
    a = GraphSelector(trained.build(), dataset.graph, features, trained.threshold).probs_from_inputs(data.steps)
    b = GraphSelector(loaded.build(), dataset.graph, features, loaded.threshold).probs_from_inputs(data.steps)
    assert torch.equal(a, b)


def test_checkpoint_refuses_another_graph(trained) -> None:
    other = ApiGraph(graph_id="other", apis=[ApiSpec(name="a", description="a")], edges=[])
    with pytest.raises(CheckpointError, match="retrain"):
        trained.check_graph(other)


def test_unreadable_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read"):
        PlannerCheckpoint.load(bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        PlannerCheckpoint.load(tmp_path / "missing.pt")


def test_shipped_checkpoint_matches_the_shipped_graph(ultrasound_graph: ApiGraph) -> None:
    checkpoint = PlannerCheckpoint.load(SHIPPED)
    checkpoint.check_graph(ultrasound_graph)
    assert checkpoint.metrics["test_accuracy"] > checkpoint.metrics["untrained_test_accuracy"]


def test_feature_cache_persists_and_skips_the_encoder(tmp_path: Path) -> None:
    first = build_features("minilm", None, tmp_path)
    vectors = first.encode(["scan the liver", "publish the report"])
    calls: list[list[str]] = []
    second = build_features("minilm", None, tmp_path)
    real = second.encoder.encode
    second.encoder.encode = lambda texts: (calls.append(list(texts)), real(texts))[1]  # type: ignore[method-assign]
    again = second.encode(["publish the report", "scan the liver"])
    assert calls == [] and torch.equal(again, vectors.flip(0))
    second.encode(["a new text"])
    assert calls == [["a new text"]]


def test_text_prior_needs_the_vertices_own_encoder() -> None:
    with pytest.raises(ValueError, match="text_prior"):
        LLMEG(LLMEGConfig(vertex_dim=8, step_dim=6))
    LLMEG(LLMEGConfig(vertex_dim=8, step_dim=6, text_prior=False))


def test_request_logits_take_the_max_over_each_requests_subtasks() -> None:
    logits = torch.tensor([[0.0, 5.0], [3.0, -1.0], [1.0, 1.0]])
    owner = torch.tensor([0, 0, 1])
    assert torch.equal(request_logits(logits, owner, 2), torch.tensor([[3.0, 5.0], [1.0, 1.0]]))


def test_selection_takes_each_subtasks_best_and_extras_above_threshold() -> None:
    probs = torch.tensor([[0.9, 0.6, 0.1], [0.2, 0.1, 0.7]])
    assert select_vertices(probs, ["a", "b", "c"], threshold=0.95) == ["a", "c"]
    assert select_vertices(probs, ["a", "b", "c"], threshold=0.5) == ["a", "c", "b"]


@pytest.mark.parametrize("directed", [False, True])
def test_encoder_variants_run_on_a_directed_graph(directed: bool) -> None:
    cfg = LLMEGConfig(vertex_dim=8, step_dim=16, graph_hidden=16, graph_dim=16, proj_dim=16, decoder_hidden=8,
                      directed=directed)
    model = LLMEG(cfg).eval()
    edges = graph_edge_index([(0, 1), (1, 2)], 3, directed=directed)
    assert edges.shape[1] == (2 if directed else 4)
    out = model(torch.randn(3, 8), edges, torch.randn(5, 16))
    assert out.shape == (5, 3) and torch.isfinite(out).all()


def test_directed_encoder_tells_direction_apart() -> None:
    torch.manual_seed(0)
    cfg = LLMEGConfig(vertex_dim=4, step_dim=8, graph_hidden=8, graph_dim=8, proj_dim=8, decoder_hidden=8,
                      directed=True, dropout=0.0)
    model = LLMEG(cfg).eval()
    x = torch.eye(3, 4)
    forward = model.vertex_embeddings(x, graph_edge_index([(0, 1)], 3, directed=True))
    backward = model.vertex_embeddings(x, graph_edge_index([(1, 0)], 3, directed=True))
    assert not torch.allclose(forward, backward)


def test_set_accuracy_counts_exact_sets(dataset, features) -> None:
    samples = dataset.take(dataset.test_ids[:3])
    data = encode_samples(features, dataset.graph, samples, True)
    index = {n: i for i, n in enumerate(dataset.graph.names())}
    perfect = torch.zeros(data.steps.shape[0], len(index))
    for row, target in enumerate(data.step_target.tolist()):
        perfect[row, target] = 1.0
    assert set_accuracy(data, perfect, 0.5) == 1.0
    assert set_accuracy(data, torch.roll(perfect, 1, dims=1), 0.5) == 0.0


def test_training_rejects_an_empty_split(dataset, features) -> None:
    with pytest.raises(ValueError, match="no training samples"):
        train_llmeg(dataset.graph, [], [], features, "minilm", TrainConfig(epochs=1), progress=False)




def test_an_api_named_verbatim_is_certain_for_its_subtask(dataset, features, trained) -> None:
    selector = GraphSelector(trained.build(), dataset.graph, features, trained.threshold)
    out = selector.select("Scan the liver.", ["Call breath_hold now", "then something vague"])
    names = dataset.graph.names()
    assert float(out.probs[0, names.index("breath_hold")]) == 1.0
    assert "breath_hold" in out.selected
    assert selector.mentioned("use the breath_hold_extra tool") == []
