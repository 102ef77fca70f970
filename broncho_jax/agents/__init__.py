"""The long-term strategic agent and the consensus with the reactive agent (paper: "Long-term Strategic Agent").

Imported by the thin runtime: standard library, numpy and OpenCV only (never flax, optax, orbax, grain or
tensorflow_datasets; tests/agents/test_import_hygiene.py checks it in a fresh interpreter).
  preop      -- PreopGuidance (route priors, 10-frame majority vote), TriggerMonitor (stagnation, forward bias)
  llm        -- parse_plan (strict answer schema), PromptTemplates, LLMGuidance (penultimate-bifurcation query)
  providers  -- GeminiProvider, OpenAIChatProvider, SimulatedProvider, complete_with_retries
  consensus  -- Consensus (top-3 preop / top-5 LLM / world-model critic), Decision, StrategicProposal
  strategic  -- StrategicAgent: all of the above per control cycle, with a decision log
"""
from __future__ import annotations

from broncho_jax.agents.consensus import SOURCES, Consensus, Decision, StrategicProposal, topk_from_logits
from broncho_jax.agents.llm import (ActionPlan, LLMGuidance, LLMResult, NavigationContext, PlanRejected,
                                    PromptTemplates, parse_plan)
from broncho_jax.agents.preop import FORWARD_BIAS, STAGNATION, PreopGuidance, TriggerMonitor
from broncho_jax.agents.providers import (GeminiProvider, OpenAIChatProvider, Provider, ProviderError,
                                          SimulatedProvider, complete_with_retries)
from broncho_jax.agents.strategic import CycleContext, StrategicAgent

__all__ = [
    "SOURCES", "Consensus", "Decision", "StrategicProposal", "topk_from_logits",
    "ActionPlan", "LLMGuidance", "LLMResult", "NavigationContext", "PlanRejected", "PromptTemplates", "parse_plan",
    "FORWARD_BIAS", "STAGNATION", "PreopGuidance", "TriggerMonitor",
    "GeminiProvider", "OpenAIChatProvider", "Provider", "ProviderError", "SimulatedProvider",
    "complete_with_retries",
    "CycleContext", "StrategicAgent",
]
