"""The ``uspilot`` command line.

``route`` and ``plan`` print one JSON object (or one per input line with ``--file``): other tools parse
this output, so it carries nothing else on stdout. Errors go to stderr with a non-zero exit.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from server.llm import LLMBackend
    from server.services import Services

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_NO_ADVISORY_WARNINGS", "1")

app = typer.Typer(help="USPilot: robotic ultrasound assistant (router, planner, QA, robot link).",
                  no_args_is_help=True, pretty_exceptions_enable=False)
bench_app = typer.Typer(help="Benchmarks that print their figures (ratios, percentiles).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
train_app = typer.Typer(help="Train the router, the live-command head (and later adapters) and the planner.",
                        no_args_is_help=True)
app.add_typer(train_app, name="train")
data_app = typer.Typer(help="Datasets: build the Instruction Set and the Question Set.", no_args_is_help=True)
app.add_typer(data_app, name="data")

# The robot PC's commands live with the robot agent; mounted here so one `uspilot` serves both sides.
from robot_agent import cli as robot_cli

app.command("agent")(robot_cli.agent)
app.add_typer(robot_cli.sim_app, name="sim")
bench_app.command("control")(robot_cli.bench_control)
bench_app.command("redis")(robot_cli.bench_redis)
bench_app.command("faults")(robot_cli.bench_faults)
bench_app.command("agent-memory")(robot_cli.bench_agent_memory)
from server.bench import soak_cli  # light; the soak itself is imported lazily

bench_app.command("soak")(soak_cli.bench_soak)
from server.loadtest import cli as loadtest_cli  # the load tester (server/loadtest/), light to import
from server.security import cli as auth_cli

app.command("loadtest")(loadtest_cli.loadtest)
from server.voice import cli as voice_cli

app.command("voice")(voice_cli.voice)
bench_app.command("voice")(voice_cli.bench_voice)
app.add_typer(auth_cli.auth_app, name="auth")

EXIT_BAD_INPUT = 2
EXIT_UNAVAILABLE = 3

TextArg = Annotated[str | None, typer.Argument(help="The request text.")]
FileOpt = Annotated[Path | None, typer.Option("--file", "-f", help='JSONL file, one {"text": ...} a line.')]


def _fail(message: str, code: int = EXIT_BAD_INPUT) -> None:
    typer.echo(f"uspilot: {message}", err=True)
    raise typer.Exit(code)


def _read_texts(text: str | None, file: Path | None) -> list[str]:
    """All request texts, checked before any model work so bad input never yields partial output."""
    from server.services import RequestTextError, check_request_text

    if (text is None) == (file is None):
        _fail("give either TEXT or --file F.jsonl")
    if text is not None:
        raw = [(None, text)]
    else:
        try:
            lines = file.read_text(encoding="utf-8").split("\n")  # not splitlines: U+2028 may sit inside JSON strings
        except (OSError, UnicodeDecodeError) as exc:
            _fail(f"cannot read {file}: {exc}")
        raw = []
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                _fail(f"{file}:{number}: not JSON ({exc.msg})")
            if not isinstance(obj, dict) or "text" not in obj:
                _fail(f'{file}:{number}: expected an object with a "text" field')
            raw.append((number, obj["text"]))
        if not raw:
            _fail(f"{file} holds no requests")
    texts = []
    for number, value in raw:
        try:
            texts.append(check_request_text(value))
        except RequestTextError as exc:
            _fail(f"{file}:{number}: {exc}" if number else str(exc))
    return texts


def _services() -> Services:
    from server.llm.base import ModelNotAvailableError
    from server.services import build_services
    from server.settings import get_settings

    try:
        return build_services(get_settings())
    except ModelNotAvailableError as exc:
        _fail(str(exc), EXIT_UNAVAILABLE)


def _emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj, ensure_ascii=False) + "\n")
    sys.stdout.flush()


def _run_each(text: str | None, file: Path | None, handle: Callable[[Services, str], dict]) -> None:
    """Check every input first, load the model once, then print one JSON object per request, in order."""
    texts = _read_texts(text, file)
    services = _services()
    for t in texts:
        _emit(handle(services, t))


@app.command()
def route(text: TextArg = None, file: FileOpt = None) -> None:
    """Classify requests as a question (qa) or a robot command (robot)."""
    _run_each(text, file, lambda s, t: s.router.route(t).model_dump(mode="json"))


@app.command()
def plan(text: TextArg = None, file: FileOpt = None) -> None:
    """Route requests and plan a validated API chain for commands."""
    _run_each(text, file, lambda s, t: s.plan(t).to_json())


@app.command()
def answer(text: TextArg = None, file: FileOpt = None,
           adapter: Annotated[str | None, typer.Option(help='Generate with "base" or "qa" (default: the grounded answer, '
                                                             'settings answer.method).')] = None
           ) -> None:
    """Answer questions: an extract of the shipped sources with its citation, a referral, or emergency advice."""
    from server.llm.base import AdapterNotFoundError

    def handle(s: Services, t: str) -> dict:
        try:
            return s.answer(t, adapter).model_dump(mode="json")
        except AdapterNotFoundError as exc:
            _fail(exc.args[0])
            raise
    _run_each(text, file, handle)


@app.command()
def serve(host: Annotated[str | None, typer.Option(help="Bind address (settings: USPILOT_HOST).")] = None,
          port: Annotated[int | None, typer.Option(help="Port (settings: USPILOT_PORT).")] = None) -> None:
    """Run the HTTP service (model loads once at start-up)."""
    import uvicorn

    from server.api.app import create_app
    from server.settings import get_settings

    settings = get_settings()
    # The app logs every request itself (JSON, with its request id and without the query string, which
    # may carry an event stream's access token); uvicorn's own access log would repeat it, token and all.
    uvicorn.run(create_app(settings), host=host or settings.host, port=port or settings.port, log_level="info",
                access_log=False)


@app.command()
def demo(port: Annotated[int, typer.Option(help="Port for the demo server; 0 picks a free one.")] = 0) -> None:
    """Start Redis (if none answers) and the server, send sample requests over HTTP, print the answers."""
    from server.demo import run_demo

    raise typer.Exit(run_demo(port))


@app.command("graph")
def graph_check(path: Annotated[Path, typer.Argument(help="Graph JSON (ours or GNN4TaskPlan graph_desc.json).")]
                ) -> None:
    """Load and validate an API graph file; print its size."""
    from pydantic import ValidationError

    from shared.errors import GraphFormatError
    from shared.graph_io import load_graph

    try:
        graph = load_graph(path)
    except (GraphFormatError, ValidationError) as exc:
        _fail(str(exc))
    _emit({"graph_id": graph.graph_id, "apis": len(graph.apis), "edges": len(graph.edges)})


@bench_app.command("llm")
def bench_llm(
    out: Annotated[Path | None, typer.Option(help="Also write the figures as JSON here.")] = None,
    repeats: Annotated[int, typer.Option(min=1, help="Timed repeats per measurement.")] = 3,
) -> None:
    """Model load (cold/cached), forward latency at batch 1/8/32 and tokens/s, in fp32 and bf16."""
    from server.bench.llm import run_llm_bench

    report = run_llm_bench(repeats=repeats)
    if out:
        out.write_text(json.dumps(report, indent=2))
    _emit(report)


@bench_app.command("baselines")
def bench_baselines(
    data: Annotated[Path | None, typer.Option(help="Folder with routing/subtask_api/live_commands.jsonl.")] = None,
    out: Annotated[Path | None, typer.Option(help="Also write the figures as JSON here.")] = None,
) -> None:
    """Accuracy and latency of the prompted router, API selection and live-command detection."""
    from server.bench.baselines import DEFAULT_PROBES, run_baselines_bench

    folder = data or DEFAULT_PROBES
    missing = [n for n in ("routing.jsonl", "subtask_api.jsonl", "live_commands.jsonl") if not (folder / n).is_file()]
    if missing:
        _fail(f"{folder} lacks {', '.join(missing)}")
    report = run_baselines_bench(folder)
    if out:
        out.write_text(json.dumps(report, indent=2))
    _emit(report)


@bench_app.command("understanding")
def bench_understanding(
    sections: Annotated[str, typer.Option(help="Comma-separated: router, success, qa.")] = "router,success,qa",
    limit: Annotated[int | None, typer.Option(min=1, help="Quick run: N per router class, per success group, "
                                                          "N QA questions.")] = None,
    skip: Annotated[int, typer.Option(min=0, help="Success table: pass over the first N requests of each group "
                                                  "(with --limit, a slice the default run does not read).")] = 0,
    data: Annotated[Path, typer.Option(help="Question Set built by `uspilot data build` (router section).")] = Path(
        "data/build/question_set.jsonl"),
    records: Annotated[Path | None, typer.Option(help="Write each success-table request here as it finishes.")
                       ] = None,
    markdown: Annotated[Path | None, typer.Option(help="Also write the tables as Markdown here.")] = None,
    decompose_adapter: Annotated[str | None, typer.Option(help='Success table: decompose with this adapter '
                                                               '("robot"; default: the configured one).')] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print only the JSON object (no progress on stderr).")
                       ] = False,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON here.")] = None,
) -> None:
    """Router table (trained router vs zero-shot, semantic-router, direct fine-tune), the pipeline's success
    rates by group, and QA answer quality (ROUGE-L, MiniLM cosine)."""
    from server.bench.understanding import SECTIONS, run_understanding
    from server.bench.understanding_report import markdown_tables
    from server.llm.base import AdapterNotFoundError

    chosen = [s.strip() for s in sections.split(",") if s.strip()]
    bad = [s for s in chosen if s not in SECTIONS]
    if not chosen or bad:
        _fail(f"--sections takes a comma-separated subset of {', '.join(SECTIONS)}"
              + (f" (not {', '.join(bad)})" if bad else ""))
    if "router" in chosen and not data.is_file():
        _fail(f"{data} not found: build it with `uspilot data build --shared ../shared/data`")
    services = _services()
    progress = None if as_json else (lambda m: typer.echo(m, err=True))
    try:
        report = run_understanding(services, sections=chosen, limit=limit, skip=skip, question_set=data, records=records,
                                   decompose_adapter=decompose_adapter, progress=progress)
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    except AdapterNotFoundError as exc:
        _fail(exc.args[0])
    finally:
        services.close()
    if out:
        out.write_text(json.dumps(report, indent=2, ensure_ascii=False) + "\n")
    if markdown:
        markdown.write_text(markdown_tables(report))
    _emit(report)


@bench_app.command("answers")
def bench_answers(
    methods: Annotated[str, typer.Option(help="Comma-separated: grounded, base (the base model), qa (the QA "
                                              "adapter).")] = "grounded,base,qa",
    sets: Annotated[str, typer.Option(help="Comma-separated QA sets: test, test_v2 (clean), dev.")
                    ] = "test,test_v2,dev",
    generated_sets: Annotated[str, typer.Option(help="The sets the generating methods (base, qa) answer: they "
                                                     "take seconds a question.")] = "test",
    generated_every: Annotated[int, typer.Option(min=1, help="The generating methods answer every N-th question "
                                                           "of a set (all methods are also scored on that "
                                                           "same subset, so they stay comparable).")] = 1,
    out: Annotated[Path | None, typer.Option(help="Write the whole report (with every answer) here.")] = None,
    markdown_out: Annotated[Path | None, typer.Option("--markdown", help="Write the tables here.")] = None,
) -> None:
    """Grounded vs generated answers on the hand-written QA sets, and the emergency check's dev/test figures."""
    import torch

    from server.bench.answers import (
        EMERGENCY_SETS,
        QA_SETS,
        answer_all,
        emergency_report,
        markdown,
        read_rows,
        route_cost_of_the_check,
        score_method,
    )
    from server.settings import get_settings

    wanted, set_names = methods.split(","), sets.split(",")
    unknown = set(wanted) - {"grounded", "base", "qa"} or set(set_names) - set(QA_SETS)
    if unknown:
        _fail(f"unknown method or set {sorted(unknown)}")
    services = _services()
    passages = {p.id: p.text for p in services.grounded.index.passages} if services.grounded else {}
    answerers = {"grounded": lambda q: services.answer(q), "base": lambda q: services.qa.answer(q, "base"),
                 "qa": lambda q: services.qa.answer(q, "qa")}
    report: dict = {"cpu": torch.backends.cpu.get_cpu_capability(), "dtype": get_settings().llm.dtype, "qa": {}}
    def save() -> None:  # after every method, so a long run that is cut short keeps what it measured
        if out:
            out.write_text(json.dumps(report, indent=2, ensure_ascii=False) + "\n")

    for name in set_names:
        rows = read_rows(QA_SETS[name])
        report["qa"][name] = {}
        generated_here = name in generated_sets.split(",")
        for method in wanted:
            if method != "grounded" and (not generated_here or generated_every > 1):
                continue
            if method == "grounded" and services.grounded is None:
                _fail("the grounded method is off (USPILOT_ANSWER__METHOD=generate)")
            answers, seconds = answer_all(answerers[method], rows)
            report["qa"][name][method] = score_method(rows, answers, seconds, passages)
            save()
        if generated_every > 1 and generated_here:
            subset = rows[::generated_every]
            report["qa"][f"{name} (every {generated_every}th)"] = sub = {}
            for method in wanted:
                answers, seconds = answer_all(answerers[method], subset)
                sub[method] = score_method(subset, answers, seconds, passages)
                save()
    if services.emergency is not None:
        report["emergency"] = {name: emergency_report(services.emergency.scores, services.emergency.threshold, path)
                               for name, path in EMERGENCY_SETS.items()}
        report["route_ms"] = route_cost_of_the_check(services, [r["question"] for r in read_rows(QA_SETS["test"])])
    save()
    if markdown_out:
        markdown_out.write_text(markdown(report))
    typer.echo(markdown(report))


@data_app.command("build")
def data_build(
    shared: Annotated[Path | None, typer.Option(help="../shared/data; without it only the Instruction Set is built.")
                      ] = Path("../shared/data"),
    instructions_out: Annotated[Path, typer.Option(help="Folder for instruction_set.jsonl.")] = Path(
        "data/instructions"),
    questions_out: Annotated[Path, typer.Option(help="Folder for question_set.jsonl.")] = Path("data/build"),
    seed: Annotated[int, typer.Option(help="Seed of composition and splits.")] = 13,
) -> None:
    """Build the datasets reproducibly and print each file's sha256 and counts."""
    from server.datasets.build import build_all
    from server.datasets.instructions import DatasetError
    from shared.graph_io import load_shipped_graph

    if shared is not None and not shared.is_dir():
        typer.echo(f"uspilot: {shared} not found: building the Instruction Set only", err=True)
        shared = None
    try:
        report = build_all(load_shipped_graph(), shared=shared, instructions_out=instructions_out,
                           questions_out=questions_out, seed=seed)
    except (DatasetError, OSError) as exc:
        _fail(str(exc))
    _emit(report)


@data_app.command("knowledge")
def data_knowledge(
    shared: Annotated[Path, typer.Option(help="../shared/data (MedQuAD's tagged subset is read from it).")
                      ] = Path("../shared/data"),
    out: Annotated[Path, typer.Option(help="The derived passages file /answer cites.")] = Path(
        "data/knowledge/medquad.jsonl"),
) -> None:
    """Derive the MedQuAD passages the grounded answers cite (CC BY 4.0; attribution in data/knowledge)."""
    from server.datasets.knowledge import build_medquad_passages

    try:
        report = build_medquad_passages(shared, out)
    except (OSError, ValueError) as exc:
        _fail(str(exc))
    _emit(report)


@train_app.command("router")
def train_router_cmd(
    data: Annotated[Path, typer.Option(help="Question Set built by `uspilot data build`.")] = Path(
        "data/build/question_set.jsonl"),
    layer: Annotated[int, typer.Option(help="Hidden-state layer n-L (L = adapter layers; 6: see "
                                              "docs/benchmarks.md).")] = 6,
    seed: Annotated[int, typer.Option()] = 0,
    epochs: Annotated[int, typer.Option(min=1)] = 60,
    eval_limit: Annotated[int, typer.Option(help="Test items scored (0 = all).")] = 1500,
    threshold: Annotated[float, typer.Option(min=0.0, max=1.0, help="Abstain below this confidence.")] = 0.5,
    out: Annotated[Path | None, typer.Option(help="Checkpoint path (default: the shipped one).")] = None,
) -> None:
    """Train the hidden-state MLP router; writes the checkpoint and a metrics JSON beside it."""
    from server.router.hidden_state import SHIPPED
    from server.train.router import train_router

    rows, llm = _question_set_and_model(data)
    if not 0 < layer <= llm.num_layers:
        _fail(f"--layer must lie in 1..{llm.num_layers}")
    ckpt = train_router(llm, rows, layer=layer, seed=seed, epochs=epochs, eval_limit=eval_limit,
                        threshold=threshold, out=out or SHIPPED)
    _emit(ckpt.metrics)


def _question_set_and_model(data: Path) -> tuple[list, LLMBackend]:
    """The Question Set's rows (a missing file is a CLI error, before the model loads) and the backend."""
    from server.llm import get_backend
    from server.settings import get_settings
    from server.train.router import load_question_set

    try:
        rows = load_question_set(data)
    except FileNotFoundError as exc:
        _fail(str(exc))
    return rows, get_backend(get_settings().llm)


@train_app.command("adapter")
def train_adapter_cmd(
    task: Annotated[str, typer.Argument(help="qa (ultrasound QA) or robot (Instruction Set → numbered subtasks).")],
    steps: Annotated[int | None, typer.Option(min=1, help="Optimiser steps (default: qa 80, robot 60, "
                                                       "~10 min each on a loaded 2-core CPU).")] = None,
    batch_size: Annotated[int, typer.Option(min=1)] = 8,
    lr: Annotated[float | None, typer.Option(min=0.0, help="Learning rate (default: adapter 1e-2, lora 2e-3).")
                  ] = None,
    seed: Annotated[int, typer.Option()] = 0,
    max_tokens: Annotated[int, typer.Option(min=16, help="Prompt + target tokens kept per example.")] = 160,
    data: Annotated[Path | None, typer.Option(help="JSONL data (default: the project's set for TASK).")] = None,
    out: Annotated[Path | None, typer.Option(help="Checkpoint path (default: the shipped one).")] = None,
    kind: Annotated[str, typer.Option(help='"adapter" (LLaMA-Adapter) or "lora" (the same-size peft LoRA '
                                           'baseline, rank 3 on q/v of the top 24 layers, on its own model copy).'
                                      )] = "adapter",
) -> None:
    """Train a LLaMA-Adapter (prompts + zero-init gates in the top 24 layers), or with --kind lora its LoRA
    baseline (same data, steps and schedule); writes the .pt and a metrics JSON."""
    from server.llm import get_backend
    from server.llm.adapters.lora import LORA_LR
    from server.llm.hf_causal import HFCausalLM
    from server.settings import get_settings
    from server.train.adapter import DEFAULT_STEPS, AdapterTrainConfig, train_adapter, train_lora

    if task not in ("qa", "robot"):
        _fail(f"unknown adapter {task!r}: choose qa or robot")
    if kind not in ("adapter", "lora"):
        _fail(f"unknown kind {kind!r}: choose adapter or lora")
    llm = get_backend(get_settings().llm)
    if not isinstance(llm, HFCausalLM):
        _fail("adapters train on an in-process model (USPILOT_LLM__BACKEND=embedded or hf)")
    default_lr = LORA_LR if kind == "lora" else 1e-2
    cfg = AdapterTrainConfig(steps=steps or DEFAULT_STEPS[task], batch_size=batch_size, lr=default_lr if lr is None else lr,
                             seed=seed, max_tokens=max_tokens)
    train = train_lora if kind == "lora" else train_adapter
    try:
        metrics = train(llm, task, cfg=cfg, data=data, out=out)
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    _emit({k: v for k, v in metrics.items() if k != "loss_curve"})


@train_app.command("direct-router")
def train_direct_router_cmd(
    data: Annotated[Path, typer.Option(help="Question Set built by `uspilot data build`.")] = Path(
        "data/build/question_set.jsonl"),
    seed: Annotated[int, typer.Option()] = 0,
    epochs: Annotated[int, typer.Option(min=1)] = 1,
    lr: Annotated[float, typer.Option(min=0.0)] = 5e-4,
    batch_size: Annotated[int, typer.Option(min=1)] = 16,
    out: Annotated[Path | None, typer.Option(help="Checkpoint path (default: the shipped one).")] = None,
) -> None:
    """Train the direct fine-tune router baseline (LoRA, the LLM emits the class word); writes its metrics JSON."""
    from server.router.direct_finetune import SHIPPED as DIRECT_SHIPPED
    from server.train.direct_router import train_direct_router

    rows, llm = _question_set_and_model(data)
    model_dir = getattr(llm, "model_dir", None)
    if model_dir is None:
        _fail("the direct fine-tune needs a local model (the embedded or hf backend)")
    ckpt = train_direct_router(model_dir, llm.name, rows, seed=seed, epochs=epochs, lr=lr, batch_size=batch_size,
                               out=out or DIRECT_SHIPPED)
    _emit(ckpt.metrics)


@train_app.command("stop-spotter")
def train_stop_spotter_cmd(
    seed: Annotated[int, typer.Option()] = 0,
    stops: Annotated[int, typer.Option(min=10, help="Synthesised stop clips (train voices); as many clips of a "
                                       "short ordinary piece said alone.")] = 1500,
    ordinary: Annotated[int, typer.Option(min=10, help="Synthesised ordinary sentences.")] = 1500,
    epochs: Annotated[int, typer.Option(min=1)] = 16,
    max_false_stops: Annotated[float, typer.Option(min=0.0, max=1.0, help="False-stop rate on dev the threshold "
                                                   "keeps.")] = 0.01,
    out: Annotated[Path | None, typer.Option(help="Checkpoint path (default: the shipped one).")] = None,
) -> None:
    """Train the stop spotter on espeak-ng speech with noise; the threshold is chosen on the dev voices."""
    from server.train.stop_spotter import train_stop_spotter
    from server.voice.stop_spotter import SHIPPED as STOP_SHIPPED
    from server.voice.tts import SpeechError

    try:
        ckpt = train_stop_spotter(seed=seed, n_stop=stops, n_ordinary=ordinary, epochs=epochs,
                                  max_false_stops=max_false_stops, out=out or STOP_SHIPPED)
    except (SpeechError, FileNotFoundError) as exc:
        _fail(str(exc), EXIT_UNAVAILABLE)
    _emit(ckpt.metrics)


@train_app.command("live")
def train_live_cmd(
    seed: Annotated[int, typer.Option()] = 0,
    epochs: Annotated[int, typer.Option(min=1)] = 200,
    threshold_precision: Annotated[float, typer.Option(min=0.0, max=1.0,
                                                       help="Live precision on val the threshold keeps.")] = 0.98,
    out: Annotated[Path | None, typer.Option(help="Checkpoint path (default: the shipped one).")] = None,
    sentence: Annotated[bool, typer.Option(help="Add the all-MiniLM-L6-v2 sentence vector to the features.")] = True,
    extra: Annotated[bool, typer.Option(help="Also train on data/instructions/live_train_extra.jsonl (off: with "
                                             "it, one stop request fired a motion API on test).")] = False,
) -> None:
    """Train the live-command head on the router's features; writes the checkpoint and a metrics JSON beside it."""
    from server.llm import get_backend
    from server.planner.live_head import SHIPPED as LIVE_SHIPPED
    from server.router.hidden_state import SHIPPED, RouterCheckpoint
    from server.settings import get_settings
    from server.train.live import load_live_rows, load_probes, train_live

    settings = get_settings()
    router_path = settings.router.checkpoint or SHIPPED
    if not router_path.is_file():
        _fail(f"router checkpoint {router_path} is missing: the head reads the router's layer")
    try:
        rows, probes = load_live_rows(extra=extra), load_probes()
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    ckpt = train_live(get_backend(settings.llm), rows, layer=RouterCheckpoint.load(router_path).layer, probes=probes,
                      seed=seed, epochs=epochs, threshold_precision=threshold_precision, out=out or LIVE_SHIPPED,
                      sentence=sentence)
    _emit(ckpt.metrics)


@train_app.command("emergency")
def train_emergency_cmd(
    out: Annotated[Path | None, typer.Option(help="Checkpoint path (default: the shipped one).")] = None,
) -> None:
    """Train the emergency detector on data/emergency/train*.jsonl; threshold chosen on the development files."""
    from server.emergency.detector import SHIPPED
    from server.train.emergency import train_emergency

    try:
        ckpt = train_emergency(out=out or SHIPPED)
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    _emit(ckpt.metrics)


@train_app.command("scope")
def train_scope_cmd(
    out: Annotated[Path | None, typer.Option(help="Checkpoint path (default: the shipped one).")] = None,
) -> None:
    """Train the learned referral check on data/questions/scope_train*.jsonl; threshold chosen on the QA dev set."""
    from server.qa.scope_model import SHIPPED
    from server.train.scope import train_scope

    try:
        ckpt = train_scope(out=out or SHIPPED)
    except (FileNotFoundError, ValueError) as exc:
        _fail(str(exc))
    _emit(ckpt.metrics)


@train_app.command("planner")
def train_planner_cmd(
    graph: Annotated[str, typer.Option(help="A shipped graph name (ultrasound) or a graph JSON path.")] = "ultrasound",
    data: Annotated[Path, typer.Option(help="Instruction Set JSONL, or a GNN4TaskPlan/TaskBench folder.")] = Path(
        "data/instructions/instruction_set.jsonl"),
    out: Annotated[Path | None, typer.Option(help="Checkpoint path (default: the shipped one).")] = None,
    features: Annotated[str, typer.Option(help="Vertex/subtask features: minilm, llm or llm+minilm.")] = "minilm",
    epochs: Annotated[int, typer.Option(min=1)] = 60,
    lr: Annotated[float, typer.Option(min=0.0)] = 1e-3,
    batch_size: Annotated[int, typer.Option(min=1)] = 64,
    seed: Annotated[int, typer.Option()] = 0,
    directed: Annotated[bool, typer.Option(help="Edge-direction-aware encoder (DirGNN).")] = False,
) -> None:
    """Train the LLMEG planner; writes the checkpoint and a metrics JSON beside it."""
    from server.planner.samples import DatasetFormatError, load_plan_dataset
    from server.settings import get_settings
    from server.train.planner import SHIPPED, train_planner
    from shared.errors import GraphFormatError, GraphNotFoundError

    if features not in ("minilm", "llm", "llm+minilm"):
        _fail("--features must be minilm, llm or llm+minilm")
    try:
        api_graph = _load_any_graph(graph)
        dataset = load_plan_dataset(data, api_graph)
    except (GraphFormatError, GraphNotFoundError, DatasetFormatError) as exc:
        _fail(str(exc))
    settings = get_settings()
    llm = None
    if features != "minilm":
        from server.llm import get_backend

        llm = get_backend(settings.llm)
    from server.planner.llmeg.training import TrainConfig

    cfg = TrainConfig(epochs=epochs, lr=lr, batch_size=batch_size, seed=seed, directed=directed)
    try:
        ckpt = train_planner(api_graph if data.is_file() else dataset.graph, dataset, out=out or SHIPPED, cfg=cfg,
                             features_source=features, llm=llm, cache_dir=settings.llm.cache_dir)  # type: ignore[arg-type]
    except ValueError as exc:
        _fail(str(exc))
    _emit({k: v for k, v in ckpt.metrics.items() if k != "history"})


def _load_any_graph(name_or_path: str):  # type: ignore[no-untyped-def]
    from shared.graph_io import load_graph, load_shipped_graph

    path = Path(name_or_path)
    return load_graph(path) if path.suffix == ".json" or path.is_file() else load_shipped_graph(name_or_path)


@bench_app.command("planner-speed")
def bench_planner_speed(
    graph: Annotated[Path | None, typer.Option(help="Graph JSON (default: graphs/ultrasound.json).")] = Path(
        "../shared/data/gnn4taskplan/ultratool/graph_desc.json"),
    requests: Annotated[int, typer.Option(min=0, help="/plan requests timed end to end (0 = skip).")] = 20,
    repeats: Annotated[int, typer.Option(min=10)] = 300,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON here.")] = None,
) -> None:
    """LLMEG selection latency (GCN + decoder, decoder only) and /plan p50/p95 by stage."""
    from server.bench.plan_speed import run_planner_speed

    if graph is not None and not graph.is_file():
        typer.echo(f"uspilot: {graph} not found; timing graphs/ultrasound.json instead", err=True)
        graph = None
    report = run_planner_speed(graph, requests, repeats)
    if out:
        out.write_text(json.dumps(report, indent=2) + "\n")
    _emit(report)


@bench_app.command("stop")
def bench_stop_cmd(
    stops: Annotated[int, typer.Option(min=1, help="Stop clips (held-out voices, phrases and carriers).")] = 600,
    ordinary: Annotated[int, typer.Option(min=1, help="Ordinary clips (Instruction Set test requests, hard "
                                          "negatives).")] = 400,
    seed: Annotated[int, typer.Option()] = 11,
    checkpoint: Annotated[Path | None, typer.Option(help="Spotter checkpoint (default: the shipped one).")] = None,
    threshold: Annotated[float | None, typer.Option(min=0.0, max=1.0, help="Override the checkpoint's.")] = None,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON here.")] = None,
) -> None:
    """The stop spotter: stop-direction words caught, false stops on ordinary speech, latency after the word."""
    from server.bench.voice_stop import run_stop_bench
    from server.voice.stop_spotter import SHIPPED as STOP_SHIPPED
    from server.voice.tts import SpeechError

    path = checkpoint or STOP_SHIPPED
    if not path.is_file():
        _fail(f"no stop-spotter checkpoint at {path}: train one with `uspilot train stop-spotter`")
    try:
        report = run_stop_bench(n_stop=stops, n_ordinary=ordinary, seed=seed, checkpoint=path, threshold=threshold)
    except (SpeechError, FileNotFoundError) as exc:
        _fail(str(exc), EXIT_UNAVAILABLE)
    if out:
        out.write_text(json.dumps(report, indent=2) + "\n")
    _emit(report)


@bench_app.command("adapters")
def bench_adapters_cmd(
    qa_limit: Annotated[int, typer.Option(help="Held-out QA questions answered per adapter (0 = all 72).")] = 0,
    plan_limit: Annotated[int, typer.Option(help="Instruction Set test requests planned per adapter (0 = all).")] = 60,
    part: Annotated[list[str] | None, typer.Option(help="qa and/or plan (default both).")] = None,
    out: Annotated[Path | None, typer.Option(help="Also write the report here (JSON).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the whole report, samples included.")] = False,
) -> None:
    """Base model vs knowledge adapters: QA ROUGE-L on held-out questions, planner exact chain on the test split."""
    from server.bench.adapters import run_adapter_bench, write_report

    parts = part or ["qa", "plan"]
    if any(p not in ("qa", "plan") for p in parts):
        _fail("--part takes qa or plan")
    report = run_adapter_bench(_services(), qa_limit=qa_limit or None, plan_limit=plan_limit or None, parts=parts)
    if out is not None:
        write_report(report, out)
    _emit(report if as_json else {k: ({kk: vv for kk, vv in v.items() if kk != "samples"} if isinstance(v, dict) else v)
                                  for k, v in report.items()})


@bench_app.command("plan")
def bench_plan(
    dataset: Annotated[Path, typer.Option(help="GNN4TaskPlan/TaskBench folder or the Instruction Set JSONL.")] = Path(
        "../shared/data/gnn4taskplan/ultratool"),
    steps: Annotated[str, typer.Option(help="Subtasks: oracle, oracle_masked or llm.")] = "oracle_masked",
    methods: Annotated[str | None, typer.Option(help="Comma-separated subset of the methods.")] = None,
    limit: Annotated[int | None, typer.Option(min=1, help="Score only the first N test samples.")] = None,
    epochs: Annotated[int, typer.Option(min=1)] = 60,
    lr: Annotated[float, typer.Option(min=0.0)] = 1e-3,
    seed: Annotated[int, typer.Option()] = 0,
    transfer_from: Annotated[Path | None, typer.Option(help="Also test LLMEG trained on this dataset only.")] = None,
    features: Annotated[str, typer.Option(help="Encoder of vertices and subtasks: minilm, llm or llm+minilm.")
                        ] = "minilm",
    as_json: Annotated[bool, typer.Option("--json", help="Print only the JSON object.")] = False,
    out: Annotated[Path | None, typer.Option(help="Also write the JSON here.")] = None,
) -> None:
    """All planners on the same data and subtasks: node/link F1, accuracy, hallucination, ms per sample."""
    from server.bench.plan import BenchError, run_plan_bench
    from server.llm import get_backend
    from server.planner.llmeg.training import TrainConfig
    from server.planner.samples import DatasetFormatError
    from server.settings import get_settings

    if steps not in ("oracle", "oracle_masked", "llm"):
        _fail("--steps must be oracle, oracle_masked or llm")
    if features not in ("minilm", "llm", "llm+minilm"):
        _fail("--features must be minilm, llm or llm+minilm")
    if not dataset.exists():
        _fail(f"{dataset} not found (the benchmark datasets live in ../shared/data/gnn4taskplan)")
    settings = get_settings()
    try:
        report = run_plan_bench(dataset, steps=steps, methods=methods.split(",") if methods else None,  # type: ignore[arg-type]
                                limit=limit, cfg=TrainConfig(epochs=epochs, lr=lr, seed=seed),
                                transfer_from=transfer_from, llm_factory=lambda: get_backend(settings.llm),
                                cache_dir=settings.llm.cache_dir, features_source=features, progress=not as_json)
    except (BenchError, DatasetFormatError) as exc:
        _fail(str(exc))
    if out:
        out.write_text(json.dumps(report, indent=2) + "\n")
    _emit(report)


if __name__ == "__main__":
    app()
