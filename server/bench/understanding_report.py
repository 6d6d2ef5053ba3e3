"""Markdown tables of a ``uspilot bench understanding`` report (what docs/understanding.md carries)."""

from __future__ import annotations

from typing import Any

from server.bench.understanding_success import GROUPS
from server.router.hidden_state import CLASSES


def _f(x: Any, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def _pct(x: Any) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def router_table(section: dict[str, Any]) -> str:
    head = "| method | " + " | ".join(f"{c} P / R" for c in CLASSES) + \
        " | accuracy (3 classes) | argmax accuracy | intent accuracy (qa/robot) | abstained | ms/request | paper |"
    lines = [head, "|" + "---|" * (len(CLASSES) + 7)]
    for name, row in section["methods"].items():
        if "missing" in row:
            lines.append(f"| {name} | " + " | ".join("–" for _ in CLASSES) + f" | {row['missing']} | | | | | |")
            continue
        pc = row.get("per_class")
        cells = [f"{_f(pc[c]['precision'])} / {_f(pc[c]['recall'])}" if pc else "–" for c in CLASSES]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {_f(row.get('accuracy'))} | "
                     f"{_f(row.get('accuracy_argmax'))} | {_f(row['intent']['accuracy'])} | "
                     f"{row.get('abstained', row['intent']['abstained'])} | {row['ms_per_request']} | "
                     f"{_f(row.get('paper_accuracy'), 2) if row.get('paper_accuracy') else ''} |")
    return "\n".join(lines)


def success_table(section: dict[str, Any]) -> str:
    lines = ["| group | n | success (APIs in order) | with arguments | routed to robot | paper |", "|---|---|---|---|---|---|"]
    for g in GROUPS:
        row = section["groups"].get(g)
        if row:
            lines.append(f"| {g} | {row['n']} | {_pct(row['success'])} | {_pct(row['success_with_args'])} | "
                         f"{_pct(row['routed_robot'])} | {_pct(row['paper'])} |")
    lines.append(f"| all | {section['n']} | {_pct(section['success'])} | {_pct(section['success_with_args'])} | | |")
    organ_lines = ["| group | organ | n | success | with arguments |", "|---|---|---|---|---|"]
    for g in GROUPS:
        for organ, row in (section["groups"].get(g) or {}).get("by_organ", {}).items():
            organ_lines.append(f"| {g} | {organ} | {row['n']} | {_pct(row['success'])} | "
                               f"{_pct(row['success_with_args'])} |")
    return "\n".join(lines) + "\n\nBy organ:\n\n" + "\n".join(organ_lines)


def qa_table(section: dict[str, Any]) -> str:
    lines = ["| method | n | ROUGE-L F | MiniLM cosine | seconds |", "|---|---|---|---|---|"]
    for name, row in section["methods"].items():
        lines.append(f"| {name} | {section['n']} | {_f(row['rouge_l'])} | {_f(row['cosine'])} | {row['seconds']} |")
    for name, why in section.get("missing", {}).items():
        lines.append(f"| {name} | – | – | – | {why} |")
    return "\n".join(lines)


def qa_answers(section: dict[str, Any]) -> str:
    """The printed answers, question by question, every method's answer under the same reference."""
    methods = list(section["methods"].items())
    if not methods:
        return ""
    parts = []
    for k, first in enumerate(methods[0][1]["answers"]):
        lines = [f"{k + 1}. **Q:** {first['question']}  \n   **Reference:** {' '.join(first['reference'].split())}  "]
        for name, row in methods:
            if k < len(row["answers"]):
                a = row["answers"][k]
                answer = " ".join(a["answer"].split()) or "(empty)"
                lines.append(f"   **{name}** (ROUGE-L {a['rouge_l']:.3f}, cosine {a['cosine']:.3f}): {answer}  ")
        parts.append("\n".join(lines).rstrip() + "\n")
    return "\n".join(parts)


def markdown_tables(report: dict[str, Any]) -> str:
    out = [(f"Model `{report['model']}`, adapters loaded: {', '.join(report['adapters']) or 'none'}; "
           f"decomposition adapter {report.get('decompose_adapter', 'base')}, examples "
           f"{report.get('decompose_shots', 'fixed')}, bridges {'on' if report.get('bridge_gaps') else 'off'}; "
           f"dtype {report.get('dtype') or '?'}; limit {report['limit']}; "
           f"{report['seconds']} s.\n")]
    if "router" in report:
        out += ["### Router table\n", router_table(report["router"]), ""]
    if "success" in report:
        out += ["### Success rate of the full pipeline\n", success_table(report["success"]), ""]
    if "qa" in report:
        out += ["### QA answer quality\n", qa_table(report["qa"]), "", "### Answers for reading\n",
                qa_answers(report["qa"])]
    return "\n".join(out) + "\n"
