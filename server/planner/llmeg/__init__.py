"""LLMEG: the LLM-enhanced graph planner (the paper's core contribution).

- ``features``: text → vectors (the LLM's last hidden layer, or a sentence encoder), cached on disk;
- ``model``: the two-layer GCN encoder, the projection eta and the MLP selection decoder;
- ``order``: the subgraph generator that turns a selected vertex set into an executable chain;
- ``checkpoint``: what a trained model carries (weights, feature spec, calibrated threshold);
- ``planner``: request → subtasks → selection → order → arguments → :class:`shared.plan.Plan`, and
  replanning after a failed or interrupted step.
"""
