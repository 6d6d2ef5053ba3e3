"""LLaMA-Adapter knowledge adapters (learned prompts in the top L layers, zero-initialised gates)."""

from server.llm.adapters.module import (
    SHIPPED_DIR,
    AdapterBank,
    AdapterCheckpoint,
    KnowledgeAdapter,
    shipped_adapters,
)

__all__ = ["SHIPPED_DIR", "AdapterBank", "AdapterCheckpoint", "KnowledgeAdapter", "shipped_adapters"]
