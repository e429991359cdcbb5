"""Tests of cfjax.tables: the Markdown results table's columns and formatting."""

import chex

from cfjax import tables


class MarkdownTest(chex.TestCase):
  def test_column_order_and_formatting(self):
    table = {
      "blend": {
        "arl": 0.0045,
        "hf_ratio": 0.4312,
        "msd1": 0.075,
        "success": 0.9,
        "bjump": float("nan"),
      },
      "latest": {"msd1": 0.1, "Success": 0.8, "extra": 2.0, "num_episodes": 8},
    }
    text = tables.to_markdown(table, spread={"blend": {"msd1": 0.01}}, bold_best=True)
    lines = text.split("\n")
    assert lines[0] == ("| Executor | Success | MSD-Δa | Bjump | HF_ratio | ARL (ms) | extra |")
    assert lines[1] == "|---|---:|---:|---:|---:|---:|---:|"
    # ARL is given in seconds and printed in ms; NaN -> n/a; missing -> —; best bold.
    assert lines[2] == (
      "| blend | **0.900** | **0.075 ± 0.010** | n/a | **0.431** | **4.500** | — |"
    )
    assert lines[3] == "| latest | 0.800 | 0.100 | — | — | — | 2.000 |"
