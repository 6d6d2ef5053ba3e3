"""``uspilot bench agent-memory``: does the robot agent's memory stay flat from scan to scan?

The soak measures RSS across the whole service over an hour; this isolates the agent's own share in a
few minutes. One :class:`~robot_agent.runner.SimRunner` (as the daemon holds one) runs the organ's full
examination plus ``return_home`` again and again under fresh plan ids. After every step and every scan
the free heap is handed back to the OS (the daemon trims too), so what is left is memory still held, not
allocator slack. Reported: RSS after each scan, the least-squares growth per scan after warm-up, and each
API's mean RSS change, which says where a leak sits (an exam's own state shows as growth in its steps and
an equal release at the next exam's first step).
"""

from __future__ import annotations

import os
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any, Literal

import numpy as np

from robot_agent.protocols import full_exam
from robot_agent.settings import AgentSettings
from shared.graph_io import load_shipped_graph
from shared.heap import release_free_heap, resident_kb

#: Scans before the slope is judged: the first ones fill caches (GL context, shaders, segmentation priors).
DEFAULT_WARMUP_SCANS = 3
#: Growth per scan above which the bench exits 1 (the leak it was built to find held ~1.2 MB a scan).
DEFAULT_MAX_MB_PER_SCAN = 0.25


class CountingFrameSink:
    """Frames are formed and JPEG-encoded as in the daemon, then counted instead of streamed."""

    def __init__(self) -> None:
        self.frames = 0

    def publish_frame(self, *, frame_id: str, source: Literal["ultrasound", "camera_rgb", "camera_depth"], t: float,
                      encoding: Literal["jpeg", "png"], width: int, height: int, data: bytes,
                      key: bool = False) -> bool:
        self.frames += 1
        return True


def rss_mb() -> float:
    """This process's resident set (MB), from /proc (the figure the soak samples too)."""
    kb = resident_kb()
    if kb is None:
        raise RuntimeError("VmRSS missing from /proc/self/status")
    return kb / 1024


def growth_per_scan(rss: list[float], warmup: int) -> float | None:
    """Least-squares slope of RSS over the scans after ``warmup`` (MB a scan); None with under two."""
    tail = rss[warmup:]
    if len(tail) < 2:
        return None
    return float(np.polyfit(np.arange(len(tail), dtype=float), np.asarray(tail), 1)[0])


def run_memory_bench(organ: str = "thyroid", scans: int = 12, warmup: int = DEFAULT_WARMUP_SCANS,
                     settings: AgentSettings | None = None, progress: bool = False) -> dict[str, Any]:
    """Run ``scans`` full examinations on one runner; see the module docstring for the figures."""
    from robot_agent.runner import SimRunner

    if scans < warmup + 2:
        raise ValueError(f"need at least warmup + 2 = {warmup + 2} scans to fit a slope, got {scans}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    base = settings or AgentSettings()
    out_dir = Path(tempfile.mkdtemp(prefix="uspilot-memory-"))
    settings = base.model_copy(update={"exam": base.exam.model_copy(update={"output_dir": out_dir})})
    graph = load_shipped_graph(settings.daemon.graph)
    runner = SimRunner(settings, graph)
    sink = CountingFrameSink()
    rss_after: list[float] = []
    per_api: dict[str, list[float]] = {}
    statuses: list[dict[str, str]] = []
    t0 = time.monotonic()
    try:
        for k in range(scans):
            plan_id = f"memory-{uuid.uuid4().hex[:12]}"
            calls = [*((c.api, c.args) for c in full_exam(organ, graph).steps), ("return_home", {})]
            for i, (api, args) in enumerate(calls):
                before = rss_mb()
                outcome = runner.run_call(plan_id, i, api, args, None, frames=sink)
                release_free_heap()
                if k >= warmup:
                    per_api.setdefault(api, []).append(rss_mb() - before)
                if outcome.status != "completed":
                    statuses.append({"scan": str(k), "api": api, "status": outcome.status, "detail": outcome.detail})
            rss_after.append(round(rss_mb(), 2))
            if progress:
                print(f"scan {k + 1}/{scans}: RSS {rss_after[-1]:.1f} MB", flush=True)
    finally:
        runner.close()
    slope = growth_per_scan(rss_after, warmup)
    return {
        "organ": organ, "scans": scans, "warmup_scans": warmup, "frames": sink.frames,
        "duration_s": round(time.monotonic() - t0, 1),
        "rss_mb_after_each_scan": rss_after,
        "growth_mb_per_scan": None if slope is None else round(slope, 3),
        "growth_mb_total_after_warmup": round(rss_after[-1] - rss_after[warmup], 2),
        "per_api_mb_per_scan": {api: round(float(np.mean(d)), 3)
                                for api, d in sorted(per_api.items(), key=lambda kv: -float(np.mean(kv[1])))},
        "steps_not_completed": statuses,
    }
