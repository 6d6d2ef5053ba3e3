// The plan drawn as a graph of API nodes and dependency edges, in hand-written SVG (no library).
// Nodes are laid out in the plan's dependency order, a few per row; each node carries its step's live
// status in data-status, and the running one also has the class "running".

import { callText, shortWords } from "./words.js";

const SVG = "http://www.w3.org/2000/svg";
//: Each step state in a sign as well as a colour (done green and running blue differ little in contrast).
const SIGN = { started: "▶ ", completed: "✓ ", failed: "✗ ", rejected: "✗ ", interrupted: "⏸ ", skipped: "– " };
const NODE_W = 132, NODE_H = 34, GAP_X = 36, GAP_Y = 30, PAD = 12, PER_ROW = 4;

function el(name, attrs = {}, parent) {
  const e = document.createElementNS(SVG, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

/** Depth of each step: the longest chain of edges that leads to it (the plan's edges are a DAG). */
function depths(n, edges) {
  const d = new Array(n).fill(0);
  for (let pass = 0; pass < n; pass++) {
    let changed = false;
    for (const [a, b] of edges) if (d[b] < d[a] + 1) { d[b] = d[a] + 1; changed = true; }
    if (!changed) break;
  }
  return d;
}

/** Where the segment from the centre of one box towards a point leaves the box. */
function border(cx, cy, tx, ty) {
  const dx = tx - cx, dy = ty - cy;
  const s = Math.min(Math.abs((NODE_W / 2) / (dx || 1e-9)), Math.abs((NODE_H / 2) / (dy || 1e-9)));
  return [cx + dx * s, cy + dy * s];
}

export class PlanGraph {
  constructor(svg) { this.svg = svg; this.nodes = []; }

  /** Draw `steps` ([{api, args}]) and `edges` ([[i, j]]); every node starts as "pending". */
  draw(steps, edges) {
    const svg = this.svg;
    svg.replaceChildren();
    const defs = el("defs", {}, svg);
    const marker = el("marker", { id: "arrow", viewBox: "0 0 10 10", refX: "9", refY: "5", markerWidth: "7",
      markerHeight: "7", orient: "auto-start-reverse" }, defs);
    el("path", { d: "M 0 0 L 10 5 L 0 10 z", fill: "#8b949e" }, marker);
    const d = depths(steps.length, edges);
    const order = steps.map((_, i) => i).sort((a, b) => d[a] - d[b] || a - b);
    const pos = new Array(steps.length);
    order.forEach((i, k) => {
      const row = Math.floor(k / PER_ROW), col = row % 2 === 0 ? k % PER_ROW : PER_ROW - 1 - (k % PER_ROW);
      pos[i] = [PAD + col * (NODE_W + GAP_X) + NODE_W / 2, PAD + row * (NODE_H + GAP_Y) + NODE_H / 2];
    });
    const rows = Math.max(1, Math.ceil(steps.length / PER_ROW));
    const cols = Math.min(PER_ROW, Math.max(1, steps.length));
    svg.setAttribute("viewBox", `0 0 ${2 * PAD + cols * NODE_W + (cols - 1) * GAP_X} ${2 * PAD + rows * NODE_H + (rows - 1) * GAP_Y}`);
    const edgeLayer = el("g", { class: "edges" }, svg);
    for (const [a, b] of edges) {
      if (!pos[a] || !pos[b]) continue;
      const [x1, y1] = border(...pos[a], ...pos[b]);
      const [x2, y2] = border(...pos[b], ...pos[a]);
      el("path", { class: "edge", d: `M ${x1} ${y1} L ${x2} ${y2}`, "data-from": a, "data-to": b }, edgeLayer);
    }
    this.nodes = steps.map((s, i) => {
      const g = el("g", { class: "node", "data-index": i, "data-api": s.api, "data-status": "pending",
        transform: `translate(${pos[i][0] - NODE_W / 2} ${pos[i][1] - NODE_H / 2})` }, svg);
      el("rect", { width: NODE_W, height: NODE_H, rx: 6 }, g);
      const t = el("text", { x: NODE_W / 2, y: NODE_H / 2 }, g);
      t.textContent = shortWords(s);
      g.dataset.label = t.textContent;
      const title = el("title", {}, g);
      title.textContent = `${i + 1}. ${callText(s)}`;
      return g;
    });
  }

  /** A step event: colour its node; the one "started" (and not yet finished) is the running one. */
  setStatus(index, status) {
    const node = this.nodes[index];
    if (!node) return;
    node.setAttribute("data-status", status);
    node.querySelector("text").textContent = `${SIGN[status] || ""}${node.dataset.label}`;
    for (const n of this.nodes) n.classList.remove("running");
    if (status === "started") node.classList.add("running");
  }

  clearRunning() { for (const n of this.nodes) n.classList.remove("running"); }
}
