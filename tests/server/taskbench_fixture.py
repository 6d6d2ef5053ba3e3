"""A small dataset folder in TaskBench's format (graph_desc.json, data.json, split_ids.json).

TaskBench's own ground truth is not available here, so this file stands in for it: the same field
names and shapes (``Step N: Call <tool> ...`` steps, ``task_nodes`` with arguments, ``dag`` samples),
with requests written so each tool has a recognisable purpose.
"""

from __future__ import annotations

import json
import random
from itertools import pairwise
from pathlib import Path

TOOLS = {
    "Image Captioning": "Generates a caption that describes an input image.",
    "Text-to-Speech": "Reads a text aloud and returns the audio.",
    "Translation": "Translates a text into another language.",
    "Summarization": "Shortens a long text into a brief summary.",
    "Object Detection": "Finds and labels the objects in an image.",
    "Image Editing": "Edits an image according to an instruction.",
}
LINKS = [("Image Captioning", "Translation"), ("Translation", "Text-to-Speech"), ("Summarization", "Translation"),
         ("Image Captioning", "Text-to-Speech"), ("Object Detection", "Image Editing"),
         ("Summarization", "Text-to-Speech"), ("Image Editing", "Image Captioning")]
PURPOSE = {
    "Image Captioning": "describe what is shown in the photo example.jpg",
    "Text-to-Speech": "read the result out loud as audio",
    "Translation": "translate the text into French",
    "Summarization": "summarise the long article into a few lines",
    "Object Detection": "find every object in the picture street.png",
    "Image Editing": "remove the background of the image",
}


def write_taskbench_folder(folder: Path, n: int = 60, seed: int = 0) -> Path:
    rng = random.Random(seed)
    folder.mkdir(parents=True, exist_ok=True)
    nodes = [{"id": name, "desc": desc, "parameters": [{"name": "input", "type": "string", "desc": "input"}]}
             for name, desc in TOOLS.items()]
    (folder / "graph_desc.json").write_text(json.dumps(
        {"nodes": nodes, "links": [{"source": s, "target": t} for s, t in LINKS]}))
    successors: dict[str, list[str]] = {}
    for s, t in LINKS:
        successors.setdefault(s, []).append(t)
    rows, ids = [], {"single": [], "chain": [], "dag": []}
    for i in range(n):
        chain = [rng.choice(list(TOOLS))]
        for _ in range(rng.randint(0, 2)):
            nxt = successors.get(chain[-1])
            if not nxt:
                break
            chain.append(rng.choice(nxt))
        kind = "single" if len(chain) == 1 else ("dag" if i % 7 == 0 else "chain")
        steps = [f"Step {k}: Call {tool} to {PURPOSE[tool]}" for k, tool in enumerate(chain, 1)]
        rows.append({"id": f"tb-{i}", "seed": rng.randint(0, 10**6), "type": kind, "n_tools": len(chain),
                     "user_request": "Please " + ", then ".join(PURPOSE[t] for t in chain) + ".",
                     "task_steps": steps,
                     "task_nodes": [{"task": t, "arguments": ["example"]} for t in chain],
                     "task_links": [{"source": a, "target": b} for a, b in pairwise(chain)]})
        if i % 4 == 0:
            ids[kind].append(f"tb-{i}")
    (folder / "data.json").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    (folder / "split_ids.json").write_text(json.dumps({"test_ids": ids}))
    return folder
