"""The LLMEG selection network, as a few composable modules (PyTorch Geometric style).

    e_g = GCN(F_v, A)                              two layers, LeakyReLU, normalised A with self-loops
    e_f = [eta e_g ; W e_w]                        eta, W: trainable projections; e_w: one subtask's embedding
    p   = sigmoid(MLP(e_f))                        one selection probability per (subtask, vertex)

With ``text_prior`` the logit also gets a_s·cos(subtask, API text) + a_r·cos(request, API text), the
zero-shot similarity the encoder already knows, with learnt scales.

A request's probability for vertex v is the largest over its subtasks (a subtask asks for one API, a
request for the union). e_g does not depend on the request, so at serving time it is computed once per
graph and only the decoder runs per request: that is what keeps selection on a 260-API graph in the
millisecond range.

Two choices beyond the paper, both switchable in :class:`LLMEGConfig`:
- ``directed``: each layer aggregates predecessors and successors with separate weights (DirGNN,
  Rossi et al., 2023); the paper's GCN treats "A feeds B" and "B feeds A" alike.
- ``interaction="concat+product"``: the decoder's first layer also sees the elementwise product of the
  projected vertex and subtask vectors, a matching signal a concatenation MLP must otherwise learn.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import torch
from torch import nn
from torch_geometric.nn import DirGNNConv, GCNConv, SAGEConv
from torch_geometric.utils import to_undirected

Interaction = Literal["concat", "concat+product"]


@dataclass(frozen=True)
class LLMEGConfig:
    """Shapes and switches of the network; stored in every checkpoint so it rebuilds exactly."""

    vertex_dim: int
    step_dim: int
    graph_hidden: int = 256
    graph_dim: int = 256
    proj_dim: int = 256
    #: One hidden layer: it runs for every (subtask, vertex) pair, so its width sets the training cost.
    decoder_hidden: int = 128
    dropout: float = 0.1
    negative_slope: float = 0.2
    directed: bool = False
    interaction: Interaction = "concat+product"
    #: Add a learnt multiple of the cosine between the subtask's (and the request's) text vector and the
    #: API's text vector to each logit. With few training samples (TMDB's folds: 73) the projections
    #: cannot be learnt from scratch and the model overfits (validation accuracy 0.125 on fold 0); the
    #: similarity the encoder already knows is a prior the rest of the network refines.
    text_prior: bool = True
    #: Add a learnt multiple of log p_ret(v | subtask), the vote of the nearest training subtasks
    #: (``retrieval.RetrievalPrior``), to each logit. Beyond the paper; for small datasets whose training
    #: subtasks paraphrase the test ones (TMDB). The caller supplies the vote; without it the term is off.
    retrieval_prior: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


def graph_edge_index(edges: list[tuple[int, int]], num_nodes: int, directed: bool) -> torch.Tensor:
    """(2, E) edge index for the encoder: as given when direction matters, symmetrised otherwise."""
    index = torch.tensor(edges, dtype=torch.long).t().reshape(2, -1)
    return index if directed else to_undirected(index, num_nodes=num_nodes)


class GraphEncoder(nn.Module):
    """Two graph-convolution layers with LeakyReLU between them: F_v (N, vertex_dim) → e_g (N, graph_dim)."""

    def __init__(self, cfg: LLMEGConfig) -> None:
        super().__init__()

        def conv(i: int, o: int) -> nn.Module:
            if not cfg.directed:
                return GCNConv(i, o)
            # Mean aggregation (D^-1 A) per direction: symmetric GCN normalisation without self-loops, as
            # DirGNNConv runs its inner convs, gives an edge from a vertex without in-edges weight 0.
            layer = DirGNNConv(SAGEConv(i, o, aggr="mean"), alpha=0.5, root_weight=True)
            layer.conv_out.reset_parameters()  # DirGNNConv copies one conv twice: start the directions apart
            return layer

        self.conv1 = conv(cfg.vertex_dim, cfg.graph_hidden)
        self.conv2 = conv(cfg.graph_hidden, cfg.graph_dim)
        #: A skip from the input features: neighbouring APIs are often near-synonyms (flight_search,
        #: flight_ticket_changing), and two rounds of neighbourhood averaging alone blur them together.
        self.skip = nn.Linear(cfg.vertex_dim, cfg.graph_dim, bias=False)
        self.act = nn.LeakyReLU(cfg.negative_slope)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        h = self.dropout(self.act(self.conv1(x, edge_index)))
        return self.act(self.conv2(h, edge_index) + self.skip(x))


class SelectionDecoder(nn.Module):
    """MLP over [eta e_g ; e_w] for every (subtask, vertex) pair, without materialising the concatenation.

    A linear layer over a concatenation is the sum of one linear map per part, so the first layer is
    computed once per vertex and once per subtask and broadcast: (B, S, N, H) instead of (B, S, N, P+D).
    """

    def __init__(self, cfg: LLMEGConfig) -> None:
        super().__init__()
        h = cfg.decoder_hidden
        self.from_vertex = nn.Linear(cfg.proj_dim, h)
        self.from_step = nn.Linear(cfg.proj_dim, h, bias=False)
        self.product = None
        if cfg.interaction == "concat+product":
            self.product = nn.ModuleDict({"vertex": nn.Linear(cfg.proj_dim, h, bias=False),
                                          "step": nn.Linear(cfg.proj_dim, h, bias=False)})
        self.head = nn.Sequential(nn.LeakyReLU(cfg.negative_slope), nn.Dropout(cfg.dropout), nn.Linear(h, 1))

    def forward(self, vertices: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """vertices (N, P), steps (..., D) → logits (..., N)."""
        first = self.from_step(steps).unsqueeze(-2) + self.from_vertex(vertices)
        if self.product is not None:
            first = first + self.product["step"](steps).unsqueeze(-2) * self.product["vertex"](vertices)
        return self.head(first).squeeze(-1)


class LLMEG(nn.Module):
    """Graph encoder + eta + decoder; :meth:`vertex_embeddings` is the part worth caching per graph."""

    def __init__(self, cfg: LLMEGConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = GraphEncoder(cfg)
        self.eta = nn.Linear(cfg.graph_dim, cfg.proj_dim, bias=False)
        #: e_w's own projection, the counterpart of eta: subtask and request vectors are combined
        #: non-linearly before they meet the vertices (a linear map alone cannot weigh one by the other).
        self.step_proj = nn.Sequential(nn.Linear(cfg.step_dim, cfg.proj_dim), nn.LeakyReLU(cfg.negative_slope),
                                       nn.Dropout(cfg.dropout), nn.Linear(cfg.proj_dim, cfg.proj_dim))
        self.decoder = SelectionDecoder(cfg)
        self.prior_scale = None
        if cfg.text_prior:
            if cfg.step_dim != 2 * cfg.vertex_dim:
                raise ValueError("text_prior needs e_w = [subtask; request] from the vertices' own encoder")
            # a_s, a_r: at the start the model ranks like the encoder's own cosine similarity ...
            self.prior_scale = nn.Parameter(torch.tensor([10.0, 2.0]))
            self.prior_bias = nn.Parameter(torch.tensor(-5.0))
            # ... and the learnt part starts at zero (LLaMA-Adapter's zero-init gating, applied here):
            # training moves away from the prior only as far as the data supports, which is what keeps
            # a 73-sample fold from overfitting.
            nn.init.zeros_(self.decoder.head[-1].weight)
            nn.init.zeros_(self.decoder.head[-1].bias)
        self.retrieval_scale = None
        if cfg.retrieval_prior:
            # Starts at 1 (the vote's log-probability as it is); training sets how far to trust it.
            self.retrieval_scale = nn.Parameter(torch.tensor(1.0))

    def vertex_embeddings(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        """eta e_g (N, proj_dim), followed by the vertices' normalised text vectors when ``text_prior`` is on.

        One tensor, so a caller caches everything per-graph in one place.
        """
        projected = self.eta(self.encoder(x, edge_index))
        if self.prior_scale is None:
            return projected
        return torch.cat([projected, nn.functional.normalize(x, dim=-1)], dim=-1)

    def step_logits(self, vertices: torch.Tensor, steps: torch.Tensor,
                    retrieval: torch.Tensor | None = None) -> torch.Tensor:
        """Selection logits of every vertex for every subtask: steps (..., D) → (..., N).

        ``retrieval`` (..., N): log p_ret of each vertex for each subtask, used when ``retrieval_prior``.
        """
        projected = vertices[:, :self.cfg.proj_dim]
        logits = self.decoder(projected, self.step_proj(steps))
        if self.prior_scale is not None:
            text = vertices[:, self.cfg.proj_dim:]
            d = self.cfg.vertex_dim
            subtask = nn.functional.normalize(steps[..., :d], dim=-1) @ text.T
            request = nn.functional.normalize(steps[..., d:], dim=-1) @ text.T
            logits = logits + self.prior_scale[0] * subtask + self.prior_scale[1] * request + self.prior_bias
        if self.retrieval_scale is not None and retrieval is not None:
            logits = logits + self.retrieval_scale * retrieval
        return logits

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor, steps: torch.Tensor,
                retrieval: torch.Tensor | None = None) -> torch.Tensor:
        return self.step_logits(self.vertex_embeddings(x, edge_index), steps, retrieval)


def request_logits(step_logits: torch.Tensor, owner: torch.Tensor, n_requests: int) -> torch.Tensor:
    """Per-request vertex logits, the max over each request's subtasks.

    Subtasks are packed (no padding): ``step_logits`` (T, N) and ``owner`` (T,) the request of each row.
    """
    out = step_logits.new_full((n_requests, step_logits.shape[-1]), torch.finfo(step_logits.dtype).min)
    return out.scatter_reduce(0, owner.unsqueeze(-1).expand_as(step_logits), step_logits, "amax")
