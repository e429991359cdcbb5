"""The defaults table of docs/design.md §9: every :class:`cfjax.config.TrainConfig` default,
the presets that change it, the paper's value, the component's own default and why they differ.

``python -m cfjax.defaults_table`` prints it; a test checks that docs/design.md holds it.
"""

from __future__ import annotations

import dataclasses

from cfjax import awac as awac_lib
from cfjax import bc as bc_lib
from cfjax import flags
from cfjax import history as history_lib
from cfjax import networks
from cfjax.config import TrainConfig
from cfjax.presets import ENV_PRESETS, PRESETS, PRESETS_ORDER


def _component_defaults() -> dict[str, str]:
  """``{field: "Component.name = value"}`` where a component config has its own default."""
  net, bc, awac, hist = (
    networks.NetworkConfig(L=10),
    bc_lib.BCConfig(),
    awac_lib.AWACConfig(),
    history_lib.HistoryConfig(),
  )
  loss = awac.loss
  pairs = {
    "history_len": ("NetworkConfig.p", net.p),
    "hidden": ("NetworkConfig.hidden_sizes", ",".join(map(str, net.hidden_sizes))),
    "trunk": ("NetworkConfig.trunk", net.trunk),
    "log_std_min": ("NetworkConfig.log_std_min", net.log_std_min),
    "blend_against": ("make_executor('blend')", "raw"),
    "bc_batch": ("BCConfig.batch_size", bc.batch_size),
    "bc_lr": ("BCConfig.learning_rate", bc.learning_rate),
    "ema_decay": ("BCConfig.ema_decay", bc.ema_decay),
    "hist_drop": ("HistoryConfig.q", hist.q),
    "hist_noise": ("HistoryConfig.sigma", hist.sigma),
    "alpha_max": ("HistoryConfig.alpha_max", hist.alpha_max),
    "awac_batch": ("AWACConfig.batch_size", awac.batch_size),
    "actor_lr": ("AWACConfig.actor_lr", awac.actor_lr),
    "critic_lr": ("AWACConfig.critic_lr", awac.critic_lr),
    "demo_fraction": ("AWACConfig.demo_fraction", awac.demo_fraction),
    "awac_log_std_floor": ("AWACConfig.log_std_floor", awac.log_std_floor),
    "awac_likelihood_positions": ("AWACConfig.likelihood_positions", awac.likelihood_positions),
    "w_max": ("AWACLossConfig.w_max", loss.w_max),
    "temperature": ("AWACLossConfig.temperature", loss.temperature),
    "beta_kl": ("AWACLossConfig.beta_kl", loss.beta_kl),
    "lambda_h": ("AWACLossConfig.lambda_h", loss.lambda_h),
    "expectile": ("AWACLossConfig.expectile", loss.expectile),
    "gamma": ("AWACLossConfig.discount", loss.discount),
  }
  return {field: f"{where} = {_cell(value)}" for field, (where, value) in pairs.items()}


def _cell(value) -> str:
  if isinstance(value, float):
    return f"{value:.6g}"
  return str(value) if value != "" else "(empty)"


def defaults_table() -> str:
  """The Markdown table of every :class:`TrainConfig` default (docs/design.md §9 is this
  text; ``python -m cfjax.defaults_table`` prints it): value, presets that change it, the paper's
  value, the component's own default where one exists, and why they differ."""
  base, component = TrainConfig(), _component_defaults()
  lines = [
    "| flag | cfjax default | presets | paper | component default | note |",
    "|---|---|---|---|---|---|",
  ]
  for field in dataclasses.fields(TrainConfig):
    value = getattr(base, field.name)
    presets = ", ".join(
      [f"{p}: {_cell(PRESETS[p][field.name])}" for p in PRESETS_ORDER if field.name in PRESETS[p]]
      + [
        f"{env} {p}: {_cell(sizes[p][field.name])}"
        for env, sizes in ENV_PRESETS.items()
        for p in PRESETS_ORDER
        if field.name in sizes.get(p, {})
      ]
    )
    lines.append(
      f"| `{flags.flag_name(field.name)}` | {_cell(value)} | {presets} | "
      f"{field.metadata['paper']} | {component.get(field.name, '')} | "
      f"{field.metadata['note']} |"
    )
  return "\n".join(lines)


if __name__ == "__main__":
  print(defaults_table())
