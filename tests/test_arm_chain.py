"""Tests of arm_chain: the feasible chains, the reset, the switching instruction, the time
limit per subtask, and the scripted expert completing subtasks in a row.

One compiled program serves the episode tests: a vmapped scan in which each env either follows
the expert or holds its home targets (a per-env flag), so both paths share one compilation.
"""

import itertools

import cfjax  # noqa: F401  (XLA flags before jax)

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import arm_chain, common

SUBTASK_STEPS = 40  # shorter than the default 50: the expert needs at most 36 per subtask
STEPS = 130  # enough for three subtasks of the expert (about 25-33 steps each)


def _valid_by_hand(chain, slider_open: bool) -> bool:
  """An independent reading of the rules: a lift needs an empty hand and a free block; place
  and stack need that block in hand; place an empty zone; open a closed slider; close an
  open one; press an empty hand; each task at most once."""
  if len(set(chain)) != len(chain):
    return False
  hand, zone, under = None, set(), {}  # under[top] = bottom
  for task in chain:
    kind, x, y = arm_chain.TASKS[task]
    if kind == "lift":
      if hand is not None or x in under.values():
        return False
      hand = x
      zone.discard(x)
      under.pop(x, None)
    elif kind in ("place", "stack"):
      if hand != x or (kind == "place" and zone - {x}):
        return False
      hand = None
      if kind == "place":
        zone.add(x)
      else:
        under[x] = y
    elif kind in ("open", "close"):
      if hand is not None or slider_open == (kind == "open"):
        return False
      slider_open = kind == "open"
    elif hand is not None:  # press
      return False
  return True


@pytest.mark.parametrize("slider_open", [False, True])
def test_feasible_chains_are_every_valid_chain(slider_open):
  chains = arm_chain.feasible_chains(slider_open)
  want = [
    c
    for c in itertools.permutations(range(len(arm_chain.TASKS)), 5)
    if _valid_by_hand(c, slider_open)
  ]
  assert [tuple(c) for c in chains] == want
  # Hand-checked members and non-members (tasks: 0 lift red, 2 place red, 5 stack blue on red,
  # 6 open, 7 close, 8 press).
  assert (0, 2, 1, 5, 8) in want
  assert not any(c[0] in (2, 3, 4, 5) for c in want)  # nothing is in hand at the start
  assert ((6, 7, 8, 0, 2) in want) == (not slider_open)
  assert len(chains) == 78


def test_six_kinds_and_instructions_fit_the_vocabulary():
  assert len(set(arm_chain.KINDS)) >= 6
  texts = [arm_chain.instruction_text(i) for i in range(len(arm_chain.TASKS))]
  assert len(set(texts)) == len(texts)
  for text in texts:
    assert envs.detokenize(envs.tokenize(text)) == text
  assert texts[4] == "stack the red block on the blue block"
  # Earlier envs keep their vocabulary (and so their networks); ids agree everywhere.
  assert envs.make("arm_reach").vocab == envs.VOCAB[: common.BASE_VOCAB_SIZE]
  assert envs.VOCAB.index("fixture") == 8


def test_config_is_validated():
  with pytest.raises(ValueError, match="slider_fraction"):
    envs.make("arm_chain", slider_fraction=(0.2, 0.8))
  with pytest.raises(ValueError, match="press_depth"):
    envs.make("arm_chain", press_depth=0.02)
  with pytest.raises(ValueError, match="subtask_steps"):
    envs.make("arm_chain", subtask_steps=0)


@pytest.fixture(scope="module")
def episodes():
  """Four episodes (expert on the first two, held home targets on the last two)."""
  env = envs.make("arm_chain", subtask_steps=SUBTASK_STEPS)

  def one(key, use_expert):
    k_reset, k_run = jax.random.split(key)
    state = env.reset(k_reset)
    hold = env._q_to_action(jnp.asarray(env._home_q), -1.0)  # noqa: SLF001

    def body(s, k):
      action = jnp.where(use_expert, env.expert(s, k), hold)
      s = env.step(s, action)
      return s, (s.info["instruction"], s.info["completed"], s.reward, s.done, s.obs)

    final, trace = jax.lax.scan(body, state, jax.random.split(k_run, STEPS))
    return state, final, trace

  keys = jax.random.split(jax.random.PRNGKey(3), 4)
  use = jnp.array([True, True, False, False])
  state0, final, trace = jax.device_get(jax.jit(jax.vmap(one))(keys, use))
  return env, state0, final, trace


def test_reset_layout(episodes):
  env, s0, _, _ = episodes
  assert env.num_subtasks == 5 and env.horizon == 5 * SUBTASK_STEPS
  assert env.observation_size == 54 and env.action_size == 7
  chex.assert_shape(s0.obs, (4, 54))
  for b in range(4):
    chain = s0.info["chain"][b]
    np.testing.assert_array_equal(
      s0.info["instruction"][b], envs.tokenize(arm_chain.instruction_text(int(chain[0])))
    )
    assert _valid_by_hand(tuple(int(c) for c in chain), bool(s0.obs[b, 46] > 0.05))
  # The blocks lie on opposite sides of y = 0, on the table, and the observation lists them.
  red, blue = s0.obs[:, 22:25], s0.obs[:, 34:37]
  assert np.all(red[:, 1] * blue[:, 1] < 0)
  np.testing.assert_allclose(red[:, 2], arm_chain.BLOCK_HALF, atol=1e-6)
  np.testing.assert_array_equal(s0.info["completed"], 0)


def test_expert_completes_subtasks_and_the_instruction_follows(episodes):
  _, s0, final, (instruction, completed, reward, done, obs) = episodes
  assert np.all(final.info["completed"][:2] >= 3), final.info["completed"]
  for b in range(2):
    chain = s0.info["chain"][b]
    for t in range(STEPS):
      k = min(int(completed[b, t]), 4)
      # After step t the instruction names the first subtask not yet done.
      np.testing.assert_array_equal(
        instruction[b, t], envs.tokenize(arm_chain.instruction_text(int(chain[k])))
      )
    # completed rises by one at a time; the reward is the chain's success only.
    assert set(np.diff(completed[b])) <= {0.0, 1.0}
    np.testing.assert_array_equal(
      reward[b], (np.diff(completed[b], prepend=0) > 0) & (completed[b] == 5)
    )
  assert np.all(np.isfinite(obs))


def test_a_subtask_that_times_out_ends_the_episode(episodes):
  _, _, final, (_, completed, _, done, _) = episodes
  # Holding the home pose completes nothing: the episode ends at the first time limit.
  np.testing.assert_array_equal(completed[2:], 0)
  for b in (2, 3):
    first = int(np.argmax(done[b] > 0))
    assert first == SUBTASK_STEPS - 1  # done after step index 39, i.e. the 40th step
    assert np.all(done[b, first:] == 1)
  np.testing.assert_array_equal(final.info["success"][2:], 0)
