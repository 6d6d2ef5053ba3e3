"""The understanding pipeline, built once per process and shared by the HTTP app and the CLI.

Keeping construction in one place means the CLI prints exactly what the service would answer.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TypeVar

from server.batching import BatchedLLM
from server.batching.batcher import BatchObserver
from server.emergency.detector import EMERGENCY_ADVICE, EmergencyCheck, EmergencyDetector
from server.emergency.detector import SHIPPED as EMERGENCY_SHIPPED
from server.llm import LLMBackend, ModelNotAvailableError, get_backend
from server.llm.sentence_encoder import RecentSentences, get_sentence_encoder
from server.planner.exemplars import ExemplarError, ExemplarIndex
from server.planner.live_commands import live_control_apis
from server.planner.live_head import NONE, LiveCommandHead, LiveHeadCheckpoint, safe_fallback
from server.planner.live_head import SHIPPED as LIVE_HEAD_SHIPPED
from server.planner.llmeg.checkpoint import CheckpointError, PlannerCheckpoint
from server.planner.llmeg.features import build_features
from server.planner.llmeg.planner import LLMEGPlanner
from server.planner.output import PlannerOutput, live_control_output
from server.planner.prompted import PromptedPlanner
from server.project_paths import resolve_project_path
from server.qa.base_answer import BaseModelQA
from server.qa.grounded import GroundedQA, GroundingConfig
from server.qa.knowledge import KnowledgeError, load_knowledge
from server.qa.retrieval import KnowledgeIndex
from server.qa.scope_model import SHIPPED as SCOPE_SHIPPED
from server.qa.scope_model import ScopeModel
from server.router.hidden_state import CLASS_ADAPTER, SHIPPED, FeatureCache, HiddenStateRouter, RouterCheckpoint
from server.router.prompted import PromptedRouter
from server.settings import MAX_REQUEST_CHARS, Settings
from shared.api_graph import ApiGraph
from shared.graph_io import load_shipped_graph
from shared.plan import Plan, PlanViolation, ensure_valid, validate_plan
from shared.routing import Answer, Intent, Refusal, RouteResult

_T = TypeVar("_T")

log = logging.getLogger(__name__)

class RequestTextError(ValueError):
    """A request text the service refuses; ``too_long`` tells the HTTP edge to answer 413, not 422."""

    def __init__(self, message: str, *, too_long: bool = False) -> None:
        super().__init__(message)
        self.too_long = too_long


def check_request_text(text: object) -> str:
    """The stripped text, or a clear error for empty, non-string or over-long input."""
    if not isinstance(text, str):
        raise RequestTextError(f"'text' must be a string, got {type(text).__name__}")
    stripped = text.strip()
    if not stripped:
        raise RequestTextError("'text' is empty")
    if len(stripped) > MAX_REQUEST_CHARS:
        raise RequestTextError(f"'text' has {len(stripped)} characters; the limit is {MAX_REQUEST_CHARS}",
                               too_long=True)
    try:
        stripped.encode("utf-8")
    except UnicodeEncodeError as exc:  # a lone surrogate ("\ud800"): no tokenizer can take it
        raise RequestTextError(f"'text' is not valid Unicode: a lone surrogate at character {exc.start}") from None
    return stripped


class ReplanUnavailableError(RuntimeError):
    """Replanning needs the LLMEG planner; the prompted baseline has no selector to read reasons with."""


@dataclass
class PlanResult:
    """What /plan and ``uspilot plan`` return: the route decision and, for commands, a checked plan."""

    route: RouteResult
    plan: Plan
    violations: list[PlanViolation]
    raw_subtasks: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def valid(self) -> bool:
        return not self.violations

    def to_json(self) -> dict:
        return {
            "intent": self.route.intent.value, "scores": self.route.scores, "route_method": self.route.method,
            **checked_plan_json(self.plan, self.violations),
            "emergency": self.route.emergency, "advice": EMERGENCY_ADVICE if self.route.emergency else None,
            "timings_ms": {k: round(v, 1) for k, v in self.timings_ms.items()},
        }


def checked_plan_json(plan: Plan, violations: list[PlanViolation]) -> dict:
    """The plan fields every response carries, with the graph check's outcome."""
    return {"plan_id": plan.plan_id, "graph_id": plan.graph_id, "planner": plan.planner, "subtasks": plan.subtasks,
            "steps": [s.model_dump() for s in plan.steps], "edges": [list(e) for e in plan.edges],
            "valid": not violations, "violations": [v.model_dump() for v in violations], "continues": plan.continues}


@dataclass
class Services:
    settings: Settings
    llm: LLMBackend
    graph: ApiGraph
    router: HiddenStateRouter | PromptedRouter
    planner: LLMEGPlanner | PromptedPlanner
    qa: BaseModelQA
    #: The trained live-command head; None means the planner's own (noisy-channel) detector decides.
    live_head: LiveCommandHead | None = None
    #: The emergency check run before routing (None: switched off in the settings).
    emergency: EmergencyDetector | None = None
    #: The grounded answerer /answer uses unless a request names an adapter (None: answer.method=generate).
    grounded: GroundedQA | None = None

    #: The method name of routes, plans and answers the emergency check decided.
    EMERGENCY_METHOD = "emergency"

    def __post_init__(self) -> None:
        threads = self.settings.emergency.side_threads
        #: Where the emergency check runs beside the router (None: on the request thread, before the router).
        self.check_pool: ThreadPoolExecutor | None = (
            ThreadPoolExecutor(threads, thread_name_prefix="emergency-check") if threads else None)

    def is_emergency(self, text: str) -> bool:
        """The emergency check's verdict on ``text`` (False when the check is off)."""
        return self.emergency is not None and self.emergency.check(text).emergency

    def close(self) -> None:
        """Stop the micro-batcher's worker and the emergency check's threads (the model stays loaded)."""
        if isinstance(self.llm, BatchedLLM):
            self.llm.close()
        self.stop_side_threads()

    def stop_side_threads(self) -> None:
        """Stop the emergency check's threads; later checks run on the request's own thread."""
        if self.check_pool is not None:
            self.check_pool.shutdown(wait=False, cancel_futures=True)
            self.check_pool = None

    def _timed_check(self, detector: EmergencyDetector, text: str) -> tuple[EmergencyCheck, float]:
        t0 = time.perf_counter()
        return detector.check(text), (time.perf_counter() - t0) * 1e3

    def _checked_beside(self, text: str, work: Callable[[], _T]) -> tuple[bool, float, _T]:
        """The emergency check of ``text`` and ``work()`` (the router's part of the request), together.

        The check costs about one sentence vector (15-30 ms on the 2-core AVX2 EPYCs) and the router one model
        forward; run one after the other they exceed /route's 30 ms budget. The check therefore runs on a
        side thread while ``work`` runs here (torch and the n-gram model release the GIL in their kernels),
        and the request waits for both: the verdict is always read before anything is returned, so the
        check still decides before any motion. A check that raises raises here, never reads as "no
        emergency". Returns (emergency, check ms, work's result); (False, 0, result) with the check off.
        """
        detector = self.emergency
        if detector is None:
            return False, 0.0, work()
        pending: Future[tuple[EmergencyCheck, float]] | None = None
        if self.check_pool is not None:
            try:
                pending = self.check_pool.submit(self._timed_check, detector, text)
            except RuntimeError:  # shut down: check on this thread
                pending = None
        if pending is None:
            check, check_ms = self._timed_check(detector, text)
            return check.emergency, check_ms, work()
        try:
            result = work()
        except BaseException:
            pending.result()  # an emergency check error is the louder one; otherwise the work's error stands
            raise
        check, check_ms = pending.result()
        return check.emergency, check_ms, result

    def route(self, text: str) -> RouteResult:
        """The router's decision, overridden to robot when the live-command head is sure the text is a
        live control (the same override as :meth:`plan`, so /route and /plan agree on "that hurts").
        Only the head is consulted here: it reads the router's own cached features, so it is free.
        The emergency check runs beside the router (:meth:`_checked_beside`) and overrides both."""
        text = check_request_text(text)
        emergency, _, route = self._checked_beside(text, lambda: self.router.route(text))
        if emergency:
            return self._emergency_route(route)
        if self.live_head is not None and route.intent != Intent.robot and self.live_head.detect(text) is not None:
            return self._live_route(route)
        return self._serving(route)

    def _serving(self, route: RouteResult) -> RouteResult:
        """``route`` naming the adapter that will actually serve it: the router picks the class's adapter
        (the paper's P_l), and the settings decide whether that adapter is on (answer.adapter,
        planner.decompose_adapter: only where it measured better than the base model)."""
        if route.adapter is None:
            return route
        if route.intent == Intent.robot:
            used = self._decompose_adapter
        elif route.adapter == CLASS_ADAPTER["medical"]:
            used = self.qa.default_adapter
        else:
            used = route.adapter
        return route if used == route.adapter else route.model_copy(update={"adapter": used})

    @property
    def _decompose_adapter(self) -> str:
        """The adapter the planner decomposes with (the prompted baseline has none: the base model)."""
        return getattr(self.planner, "decompose_adapter", "base")

    def _live_route(self, route: RouteResult) -> RouteResult:
        return RouteResult(intent=Intent.robot, scores=route.scores, adapter=self._decompose_adapter,
                           method=f"{route.method}+{self.live_head.method}")  # type: ignore[union-attr]

    def _emergency_route(self, route: RouteResult) -> RouteResult:
        """A route the emergency check decided: robot (the plan is a stop), flagged."""
        return RouteResult(intent=Intent.robot, scores=route.scores, adapter=None,
                           method=f"{route.method}+{self.EMERGENCY_METHOD}", emergency=True)

    def answer(self, text: str, adapter: str | None = None) -> Answer:
        """Emergency advice when the check fires; else the grounded answer, or, when ``adapter`` is named
        (or answer.method is ``generate``), the generated one (unknown adapter: AdapterNotFoundError)."""
        text = check_request_text(text)
        if self.is_emergency(text):
            return Answer(text=EMERGENCY_ADVICE, method=self.EMERGENCY_METHOD, refusal=Refusal.emergency,
                          emergency=True)
        if adapter is None and self.grounded is not None:
            return self.grounded.answer(text)
        return self.qa.answer(text, adapter)

    def plan(self, text: str) -> PlanResult:
        """Live check, route, then (for commands) decompose, select and validate. Questions get an empty plan.

        With the trained live-command head, it runs first, on the features the router reads too (one
        forward between them, through the shared ``FeatureCache``). When it is confident the request is
        a live control ("stop", "that hurts"), the plan is that single step and the intent is robot even
        if the router abstains or calls it a question: a stop or pain utterance said while the robot
        presses on a patient must never be answered with "please rephrase". When its top class is a live
        API held below the threshold, the planner's noisy-channel detector decides (the only case it
        runs); otherwise the normal path runs, and the LLMEG planner does not repeat the live check.
        """
        text = check_request_text(text)
        timings: dict[str, float] = {}
        emergency, check_ms, (route, live_api) = self._checked_beside(text, lambda: self._live_and_route(text, timings))
        if self.emergency is not None:
            timings["emergency_check"] = check_ms
        if emergency:
            return self._emergency_plan(text, route, timings)
        route = self._serving(route)
        if live_api is not None:
            if route.intent != Intent.robot:
                route = self._live_route(route)
            out = live_control_output(self.graph, text, live_api, self.planner.method, timings["live_check"])
        elif route.intent != Intent.robot:
            plan = Plan(request=text, graph_id=self.graph.graph_id, intent=Intent.qa.value,
                        planner=self.planner.method)
            return PlanResult(route=route, plan=plan, violations=[], timings_ms=timings)
        elif self.live_head is not None and isinstance(self.planner, LLMEGPlanner):
            out = self.planner.plan(text, check_live=False)  # the live check above was the whole of it
        else:
            out = self.planner.plan(text)
        timings.update({k: v for k, v in out.timings_ms.items() if not (k == "live_check" and k in timings)})
        t1 = time.perf_counter()
        violations = validate_plan(out.plan, self.graph)
        timings["validate"] = (time.perf_counter() - t1) * 1e3
        return PlanResult(route=route, plan=out.plan, violations=violations, raw_subtasks=out.raw_subtasks,
                          timings_ms=timings)

    def _live_and_route(self, text: str, timings: dict[str, float]) -> tuple[RouteResult, str | None]:
        """The live-command head's control (None: not a live control) and the router's raw decision."""
        live_api, leans_live = None, False
        if self.live_head is not None:
            t0 = time.perf_counter()
            decision = self.live_head.decision(text)
            live_api, leans_live = decision.api, decision.label != NONE
            if live_api is None and leans_live and self.planner.live is not None:
                # Top class live but below the threshold: the noisy-channel detector decides, as before the
                # head, except that it may not turn the request into a probe-moving control on its own.
                live_api = safe_fallback(decision, self.planner.live.detect(text))
            timings["live_check"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        route = self.router.route(text)
        timings["route"] = (time.perf_counter() - t0) * 1e3
        return route, live_api

    def _emergency_plan(self, text: str, route: RouteResult, timings: dict[str, float]) -> PlanResult:
        """Words of an emergency: the plan is the one stop-direction step ``interrupt`` (the probe holds,
        and an operator decides what next), validated like any plan; the route (computed beside the check)
        says why."""
        route = self._emergency_route(route)
        out = live_control_output(self.graph, text, "interrupt", self.EMERGENCY_METHOD, timings["emergency_check"])
        return PlanResult(route=route, plan=out.plan, violations=validate_plan(out.plan, self.graph),
                          raw_subtasks=out.raw_subtasks, timings_ms=timings)

    def replan(self, plan: Plan, step_index: int, outcome: str, reason: str) -> tuple[PlannerOutput, list[PlanViolation]]:
        """The rest of a checked plan after a failed or interrupted step, validated like any plan."""
        if not isinstance(self.planner, LLMEGPlanner):
            raise ReplanUnavailableError("replanning needs the LLMEG planner (USPILOT_PLANNER__METHOD=llmeg)")
        if reason.strip():
            check_request_text(reason)
        ensure_valid(plan, self.graph)
        out = self.planner.replan(plan, step_index, outcome, reason)  # type: ignore[arg-type]
        return out, validate_plan(out.plan, self.graph)


def build_router(settings: Settings, llm: LLMBackend,
                 cache: FeatureCache | None = None) -> HiddenStateRouter | PromptedRouter:
    """The configured router; the trained one needs its checkpoint and a backend with hidden states."""
    if settings.router.method == "zero-shot":
        return PromptedRouter(llm)
    path = settings.router.checkpoint or SHIPPED
    if not path.is_file():
        raise ModelNotAvailableError(f"router checkpoint {path} is missing: train one with `uspilot train router` "
                                     "or set USPILOT_ROUTER__METHOD=zero-shot")
    return HiddenStateRouter(llm, RouterCheckpoint.load(path), cache=cache)


def build_live_head(settings: Settings, llm: LLMBackend, graph: ApiGraph, router: HiddenStateRouter | PromptedRouter,
                    cache: FeatureCache | None = None, sentences: RecentSentences | None = None
                    ) -> LiveCommandHead | None:
    """The shipped live-command head, or None (the planner's detector is the fallback).

    None when live detection is off, the router is the zero-shot baseline (no hidden states to share),
    the checkpoint is absent, or it was trained for another model or graph.
    """
    if not settings.planner.detect_live_commands or not isinstance(router, HiddenStateRouter):
        return None
    if not LIVE_HEAD_SHIPPED.is_file():
        return None
    try:
        return LiveCommandHead(llm, LiveHeadCheckpoint.load(LIVE_HEAD_SHIPPED), cache=cache,
                               apis=live_control_apis(graph), stop_threshold=settings.planner.live_stop_threshold,
                               encoder=sentences)
    except ValueError as exc:
        log.warning("live-command head not used (%s); the noisy-channel detector decides", exc)
        return None


def build_planner(settings: Settings, llm: LLMBackend, graph: ApiGraph) -> LLMEGPlanner | PromptedPlanner:
    """The configured planner; LLMEG needs a checkpoint trained on this very graph.

    Its noisy-channel live detector stays: it is the fallback without a live head, decides when the
    head leans live below its threshold, and answers when the planner is called on its own.
    """
    cfg = settings.planner
    detect = cfg.detect_live_commands
    if cfg.method == "prompted":
        return PromptedPlanner(llm, graph, max_subtasks=cfg.max_subtasks, subtask_tokens=cfg.subtask_tokens,
                               selection=cfg.selection, detect_live_commands=detect)
    from server.train.planner import SHIPPED

    path = cfg.checkpoint or SHIPPED
    try:
        checkpoint = PlannerCheckpoint.load(path)
        features = build_features(checkpoint.features, llm, settings.llm.cache_dir)  # type: ignore[arg-type]
        exemplars = (ExemplarIndex.from_file(resolve_project_path(cfg.exemplars), features,
                                             skip_single=live_control_apis(graph))
                     if cfg.decompose_shots == "retrieved" else None)
        return LLMEGPlanner(llm, graph, checkpoint, features, max_subtasks=cfg.max_subtasks,
                            subtask_tokens=cfg.subtask_tokens, order=cfg.order, beam_width=cfg.beam_width,
                            detect_live_commands=detect, decompose_adapter=cfg.decompose_adapter,
                            exemplars=exemplars, shots=cfg.decompose_shots_k, bridge=cfg.bridge_gaps,
                            mentions=cfg.mentions)
    except CheckpointError as exc:
        raise ModelNotAvailableError(f"{exc}; or set USPILOT_PLANNER__METHOD=prompted") from None
    except ExemplarError as exc:
        raise ModelNotAvailableError(str(exc)) from None


def build_emergency(settings: Settings, sentences: RecentSentences | None = None) -> EmergencyDetector | None:
    """The emergency check, or None when switched off; a missing checkpoint is an error, not a silent off."""
    if not settings.emergency.enabled:
        log.warning("the emergency check is OFF (USPILOT_EMERGENCY__ENABLED=false): measurements only")
        return None
    path = settings.emergency.checkpoint or EMERGENCY_SHIPPED
    if not path.is_file():
        raise ModelNotAvailableError(f"emergency checkpoint {path} is missing: train one with `uspilot train "
                                     "emergency`")
    return EmergencyDetector.load(path, sentences)


def build_grounded(settings: Settings, sentences: RecentSentences | None = None) -> GroundedQA | None:
    """The grounded answerer over the shipped passages (None when answer.method is ``generate``)."""
    cfg = settings.answer
    if cfg.method != "grounded":
        return None
    try:
        passages = load_knowledge()
    except KnowledgeError as exc:
        raise ModelNotAvailableError(str(exc)) from None
    scope_path = cfg.scope_checkpoint or SCOPE_SHIPPED
    if not scope_path.is_file():
        raise ModelNotAvailableError(f"referral checkpoint {scope_path} is missing: train one with `uspilot train "
                                     "scope`")
    index = KnowledgeIndex(passages, build_features("minilm", None, settings.llm.cache_dir))
    return GroundedQA(index, GroundingConfig(min_score=cfg.min_score, max_sentences=cfg.max_sentences),
                      scope_model=ScopeModel.load(scope_path, sentences))


def build_services(settings: Settings, batch_observer: BatchObserver | None = None) -> Services:
    """Load the model (once per process) and the graph, and wire the router, planner and QA to them.

    With batching on, every model call goes through one micro-batcher, so concurrent requests share
    forward passes; ``batch_observer`` hears of each batch (the metrics). The router and the live head
    share one feature cache, so a /plan request pays one hidden-state forward for both.
    """
    llm: LLMBackend = get_backend(settings.llm)
    if settings.batching.enabled:
        llm = BatchedLLM(llm, settings.batching, batch_observer)
    graph = load_shipped_graph(settings.planner.graph)
    cache = FeatureCache()
    router = build_router(settings, llm, cache)
    if isinstance(router, HiddenStateRouter) and (prepare := getattr(llm, "prepare_features", None)) is not None:
        prepare(router.checkpoint.layer)
    # One sentence vector per request for the live head and the emergency check.
    sentences = RecentSentences(get_sentence_encoder())
    live_head = build_live_head(settings, llm, graph, router, cache, sentences)
    return Services(
        settings=settings, llm=llm, graph=graph, router=router,
        planner=build_planner(settings, llm, graph),
        qa=BaseModelQA(llm, max_new_tokens=settings.answer.answer_tokens, default_adapter=settings.answer.adapter),
        live_head=live_head, emergency=build_emergency(settings, sentences), grounded=build_grounded(settings, sentences),
    )
