"""Ablations of the hierarchy on the held-out phantom: the paper's rules vs ours (agents/navigator.py), ours
without dense priors or without switch oversight, consensus off, critic off, preop off, LLM off, top-K values,
and early vs late fusion of the reactive agent. 600 steps (configs/closed_loop.py): every component can fire.

  broncho eval --config experiments/closed_loop_ablations.py:small,reactive=runs/reactive_small --workdir runs/abl

`late=DIR` (a reactive run trained with `fusion=late`) adds the fusion ablation. `sweep()` lists the same variants
as overrides for `broncho sweep` (one work directory per variant) when they should run as separate jobs.
"""
from broncho_jax.configs import closed_loop as experiment


def variants(a: dict) -> list[dict]:
  r = a["reactive"]
  m = lambda name, kind, run, **kw: experiment.method(name, kind, run, **({"hierarchy": "ours"} | kw))  # noqa: E731
  out = [m("ours", "ours", r), m("vint", "reactive", r), m("paper_rules", "ours", r, hierarchy="paper"),
         m("no_dense_prior", "ours", r, dense_prior=False), m("no_oversight", "ours", r, oversight=False),
         m("no_consensus", "ours", r, consensus=False), m("no_critic", "ours", r, critic=False),
         m("no_preop", "ours", r, preop=False, dense_prior=False), m("no_llm", "ours", r, llm=False),
         m("preop_top1", "ours", r, preop_topk=1), m("preop_top5", "ours", r, preop_topk=5),
         m("llm_top3", "ours", r, llm_topk=3), m("llm_top7", "ours", r, llm_topk=7)]
  if a.get("late"):
    out.append(m("ours_late_fusion", "ours", a["late"]))
  return out


def get_config(arg=None):
  a = experiment.parse_arg(arg)
  methods = [experiment.method("expert", "expert")] + variants(a)
  return experiment.closed_loop_config("ablations", a, {}, methods)


def sweep() -> list[dict]:
  """One job per hierarchy variant: `methods` replaced by [expert, variant]."""
  a = experiment.parse_arg("small")
  return [{"methods": [experiment.method("expert", "expert"), v]} for v in variants(a)]
