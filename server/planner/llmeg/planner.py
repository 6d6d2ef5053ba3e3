"""The LLMEG planner behind /plan: decompose → embed → select → order → arguments → a checked Plan.

The order is generated inside the graph (``order.py``), so every plan this produces uses only graph
APIs and graph edges; it is validated against the graph again before anything reaches the robot.
Live-control requests ("stop", "that hurts") are recognised first and planned as their single API,
exactly as the prompted baseline does.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from itertools import pairwise
from typing import Literal

import torch

from server.llm.base import LLMBackend
from server.planner.arguments import fill_args
from server.planner.exemplars import ExemplarIndex
from server.planner.live_commands import LiveCommandDetector
from server.planner.llmeg.checkpoint import PlannerCheckpoint
from server.planner.llmeg.features import CachedFeatures
from server.planner.llmeg.order import (
    CandidateScorer,
    OrderedPlan,
    TransitionScore,
    alignment_scorer,
    combined_scorer,
    decode_along_edges,
    dfs_order,
    generate_subgraph,
)
from server.planner.llmeg.selector import GraphSelector, Selection, step_inputs
from server.planner.mentions import MentionFinder, drop_unnamed, graph_order, merge_into_chain
from server.planner.output import PlannerOutput, live_control_output
from server.planner.selection import make_chooser, spoken
from server.planner.subtasks import decompose
from shared.api_graph import ApiCall, ApiGraph
from shared.plan import Plan, chain_edges

METHOD = "llmeg"
OrderMode = Literal["llm", "aligned", "dfs", "joint"]
MentionMode = Literal["none", "add", "match"]
Outcome = Literal["failed", "interrupted"]
#: Candidates per subtask the joint decoder considers.
JOINT_TOP_K = 5


class ReplanError(ValueError):
    """A replanning request that does not fit the plan (step out of range, empty plan)."""


def llm_order_scorer(llm: LLMBackend, request: str, subtasks: Sequence[str]) -> CandidateScorer:
    """The LLM's choice of the next API given the request, its subtasks and the chain so far.

    Log-probabilities are normalised over the allowed candidates, so the scorer ranks exactly the
    choices the graph permits. The numbered subtasks form a shared prefix whose KV states are reused.
    """
    lines = "\n".join(f"{i}. {s}" for i, s in enumerate(subtasks, 1))
    prefix = f"Request: {request}\nSubtasks:\n{lines}\nTools called, in order:"

    def score(path: Sequence[str], candidates: Sequence[str]) -> list[float]:
        context = "".join(f"{spoken(p)}," for p in path)
        raw = llm.score(context, [spoken(c) for c in candidates], prefix=prefix)
        top = max(raw)
        norm = top + math.log(sum(math.exp(r - top) for r in raw))
        return [r - norm for r in raw]

    return score


def order_selection(selector: GraphSelector, selection: Selection, mode: OrderMode, *, request: str,
                    subtasks: Sequence[str], llm: LLMBackend | None, beam_width: int = 3,
                    restart: bool = False, transition: TransitionScore | None = None,
                    transition_weight: float = 0.0, restart_anywhere: bool = False, bridge: bool = False) -> OrderedPlan:
    """The selected APIs as a chain inside the graph, by the ordering ``mode`` names.

    - ``dfs``: the paper's "w/o subgraph" walk, most probable first;
    - ``aligned``: the subgraph generator scored by the selector's subtask alignment;
    - ``llm``: the same, plus the LLM's score for each allowed next API (needs ``llm``);
    - ``joint``: one API per subtask, chosen and ordered together along edges (ignores the set); with
      ``transition``, a weighted prior on which API follows which joins the score; ``restart_anywhere``
      lets a subtask start a new chain even when one of its candidates could follow (benchmarks only);
    - ``bridge`` (``aligned`` and ``llm``): join a stuck chain to a selected API through the one API the
      graph puts between them (``order.generate_subgraph``).
    """
    graph = selector.graph
    if mode == "joint":
        return decode_along_edges(selector.step_top_log_probs(selection, JOINT_TOP_K), graph, transition=transition,
                                  transition_weight=transition_weight, restart_anywhere=restart and restart_anywhere)
    if mode == "dfs":
        return dfs_order(selection.selected, graph, dict(zip(selector.names, selection.request_probs().tolist())))
    scorer = alignment_scorer(selector.step_log_probs(selection))
    if mode == "llm" and llm is not None and len(selection.selected) > 1:
        scorer = combined_scorer([(1.0, scorer), (1.0, llm_order_scorer(llm, request, subtasks))])
    return generate_subgraph(selection.selected, graph, scorer, beam_width=beam_width, restart=restart, bridge=bridge)


class LLMEGPlanner:
    """A trained LLMEG selector bound to one graph, with the LLM for subtasks, order and arguments."""

    def __init__(self, llm: LLMBackend, graph: ApiGraph, checkpoint: PlannerCheckpoint, features: CachedFeatures, *,
                 max_subtasks: int, subtask_tokens: int, order: OrderMode = "llm", beam_width: int = 3,
                 detect_live_commands: bool = True, decompose_adapter: str = "base",
                 exemplars: ExemplarIndex | None = None, shots: int = 3, bridge: bool = False,
                 mentions: MentionMode = "none") -> None:
        checkpoint.check_graph(graph)
        self.llm = llm
        self.graph = graph
        self.selector = GraphSelector(checkpoint.build(), graph, features, checkpoint.threshold)
        self.order_mode = order
        self.beam_width = beam_width
        self.max_subtasks = max_subtasks
        self.subtask_tokens = subtask_tokens
        self.chooser = make_chooser("channel", llm, graph)
        self.live = LiveCommandDetector(llm, graph) if detect_live_commands else None
        #: The knowledge adapter the decomposition uses when a call names none (settings: planner.decompose_adapter).
        self.decompose_adapter = llm.resolve_adapter(decompose_adapter) or "base"
        #: Where the decomposition's worked examples come from: None, the fixed ones in ``subtasks``; else
        #: the ``shots`` training requests nearest to each request (settings: planner.decompose_shots).
        self.exemplars = exemplars
        self.shots = shots
        #: Insert the one API the graph requires between two selected ones (settings: planner.bridge_gaps).
        self.bridge = bridge
        #: "add": add the APIs the request names ("with Doppler") that the chain lacks; "match": also drop
        #: the optional ones it does not name (settings: planner.mentions; server/planner/mentions.py).
        self.mention_mode = mentions
        finder = MentionFinder(graph) if mentions != "none" else None
        self.mentions = finder if finder else None  # a graph that names no mentions has nothing to keep
        self._rank = graph_order(graph) if self.mentions else {}
        self.method = f"{METHOD}:{order}" + ("" if self.decompose_adapter == "base" else f"+adapter:{self.decompose_adapter}")

    # -- the stages ------------------------------------------------------------------------------
    def order(self, request: str, subtasks: Sequence[str], selection: Selection) -> OrderedPlan:
        return order_selection(self.selector, selection, self.order_mode, request=request, subtasks=subtasks,
                               llm=self.llm, beam_width=self.beam_width, bridge=self.bridge)

    def subtask_for(self, selection: Selection, subtasks: Sequence[str], api: str) -> str:
        """The subtask that asked for ``api`` most strongly (its arguments are read from that one)."""
        column = selection.probs[:, self.selector.names.index(api)]
        return subtasks[int(torch.argmax(column))]

    def calls(self, request: str, subtasks: Sequence[str], selection: Selection, nodes: Sequence[str]) -> list[ApiCall]:
        carried: dict = {}  # one plan, one organ: see fill_args
        return [ApiCall(api=api, args=fill_args(self.chooser, self.graph, request,
                                                 self.subtask_for(selection, subtasks, api), api, carried))
                for api in nodes]

    def with_mentions(self, request: str, steps: list[ApiCall]) -> list[ApiCall]:
        """``steps`` plus the APIs the request names and the chain lacks, where the graph puts them (and,
        in "match" mode, without the optional ones it does not name).

        An API whose ``organ`` choices exclude the plan's organ (vessel tracking on a kidney) is not
        added; an added API's arguments come from the clause that named it, with the plan's organ.
        """
        if self.mentions is None or not steps:
            return steps
        chain = [s.api for s in steps]
        if any(self._rank[a] >= self._rank[b] for a, b in pairwise(chain)):
            return steps  # not one chain along the graph: nowhere well defined to add to
        carried = {k: v for s in steps for k, v in s.args.items() if k == "organ"}
        clauses: dict[str, str] = {}
        for mention in self.mentions.find(request):
            organs = self.graph.enum(mention.api, "organ")
            if organs is None or carried.get("organ") in organs:
                clauses[mention.api] = mention.clause
        merged = merge_into_chain(self.graph, chain, clauses, self._rank)
        if self.mention_mode == "match":
            merged = drop_unnamed(self.graph, merged, clauses)
        if merged == chain:
            return steps
        have = {s.api: s for s in steps}
        return [have.get(api) or ApiCall(api=api, args=fill_args(self.chooser, self.graph, request,
                                                                 clauses.get(api, request), api, dict(carried)))
                for api in merged]

    # -- planning --------------------------------------------------------------------------------
    def plan(self, request: str, adapter: str | None = None, *, check_live: bool = True) -> PlannerOutput:
        """A plan for ``request``; ``check_live=False`` when the caller has already run the live check."""
        t0 = time.perf_counter()
        if check_live and self.live is not None and (api := self.live.detect(request)) is not None:
            return live_control_output(self.graph, request, api, self.method, (time.perf_counter() - t0) * 1e3)
        t1 = time.perf_counter()
        examples = None if self.exemplars is None else [(e.request, e.steps) for e in self.exemplars.nearest(request, self.shots)]
        subtasks, raw = decompose(self.llm, request, limit=self.max_subtasks, max_new_tokens=self.subtask_tokens,
                                  adapter=adapter or self.decompose_adapter, examples=examples)
        subtasks = subtasks or [request]
        t2 = time.perf_counter()
        inputs = step_inputs(self.selector.features, request, subtasks, remember=False)
        t3 = time.perf_counter()
        selection = self.selector.select(request, subtasks, inputs=inputs)
        t4 = time.perf_counter()
        ordered = self.order(request, subtasks, selection)
        t5 = time.perf_counter()
        steps = self.with_mentions(request, self.calls(request, subtasks, selection, ordered.nodes))
        t6 = time.perf_counter()
        plan = Plan(request=request, graph_id=self.graph.graph_id, subtasks=list(subtasks), steps=steps,
                    edges=chain_edges(len(steps)), planner=self.method)
        timings = {"live_check": t1 - t0, "decompose": t2 - t1, "embed": t3 - t2, "select": t4 - t3,
                   "order": t5 - t4, "arguments": t6 - t5}
        return PlannerOutput(plan=plan, raw_subtasks=raw, timings_ms={k: v * 1e3 for k, v in timings.items()})

    def replan(self, plan: Plan, step_index: int, outcome: Outcome, reason: str = "") -> PlannerOutput:
        """The rest of ``plan`` after step ``step_index`` was interrupted or failed.

        - interrupted: resume at the interrupted step (it did not finish), keeping its arguments;
        - failed: the reason is read as a subtask. If it points at an earlier step of the plan ("the
          patient moved" → locate again), resume there; if it points at an API the plan lacks but
          the graph lets run before one of the steps so far (e.g. gel before re-detecting the organ),
          insert it there; otherwise retry the failed step.
        The result is a chain inside the graph, validated like any plan.
        """
        if not plan.steps:
            raise ReplanError("the plan has no steps to resume")
        if not 0 <= step_index < len(plan.steps):
            raise ReplanError(f"step_index {step_index} is outside the plan's {len(plan.steps)} steps")
        start, prefix = step_index, []
        if outcome == "failed" and reason.strip():
            start, prefix = self._recovery_point(plan, step_index, reason.strip())
        steps = prefix + list(plan.steps[start:])
        subtasks = plan.subtasks[start:] if len(plan.subtasks) == len(plan.steps) else list(plan.subtasks)
        new = Plan(request=plan.request, graph_id=plan.graph_id, subtasks=subtasks, steps=steps,
                   edges=chain_edges(len(steps)), planner=f"{self.method}:replan", continues=plan.plan_id)
        note = f"{outcome} at step {step_index} ({plan.steps[step_index].api}); resume at step {start}"
        return PlannerOutput(plan=new, raw_subtasks=note + (f", first {prefix[0].api}" if prefix else ""))

    def _recovery_point(self, plan: Plan, step_index: int, reason: str) -> tuple[int, list[ApiCall]]:
        selection = self.selector.select(plan.request, [reason])
        probs = dict(zip(self.selector.names, selection.request_probs().tolist()))
        done = [s.api for s in plan.steps[:step_index + 1]]
        ranked = sorted(probs, key=probs.__getitem__, reverse=True)
        for api in ranked:
            if probs[api] < self.selector.threshold:
                break
            if api in done:
                return done.index(api), []
            # A new API fits before step j when the graph allows api → step j and step j-1 → api.
            for j in range(step_index, -1, -1):
                before_ok = j == 0 or self.graph.has_edge(done[j - 1], api)
                if self.graph.has_edge(api, done[j]) and before_ok:
                    call = ApiCall(api=api, args=fill_args(self.chooser, self.graph, plan.request, reason, api))
                    return j, [call]
        return step_index, []
