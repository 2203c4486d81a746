"""Evaluation does not hide a broken policy: actions the env cannot take are counted, a policy's training rate is
enforced, and actions of the wrong shape name the policy and both shapes (one small physics-only rollout)."""

import dataclasses
import json
import shutil
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.cli import build_parser, format_rate_table, main
from jaxact.features import OBS_STATE
from jaxact.models.policy import PolicyBase
from jaxact.sim import evaluate, so101
from sim_cases import PHYSICS

NUM_STEPS = 4
OLD_BC = Path(__file__).parents[1] / "fixtures" / "policies_before_model_interface" / "bc_tiny"


@dataclasses.dataclass(frozen=True)
class _FaultyPolicy(PolicyBase):
    """Holds the arm at home, except: step 0 sends NaN on world 0's pan, step 1 an out-of-range lift on world 0,
    step 2 an out-of-range elbow on every world."""

    control_hz: float | None = None
    action_dim: int = 6

    def initial_state(self, batch_size):
        return jnp.zeros((), jnp.int32)

    def step(self, params, state, obs):
        batch = obs[OBS_STATE].shape[0]
        action = jnp.broadcast_to(jnp.asarray(so101.HOME_LEROBOT, jnp.float32), (batch, 6))
        world0 = jnp.arange(batch) == 0
        action = action.at[:, 0].set(jnp.where((state == 0) & world0, jnp.nan, action[:, 0]))
        action = action.at[:, 1].set(jnp.where((state == 1) & world0, 1e4, action[:, 1]))
        action = action.at[:, 2].set(jnp.where(state == 2, -1e4, action[:, 2]))
        if self.action_dim != 6:
            action = jnp.zeros((batch, self.action_dim), jnp.float32)
        return action, state + 1


def test_non_finite_and_clipped_actions_are_counted_per_episode_and_reported(tmp_path):
    # The policy says it was trained at 20 Hz; run at the env's 10 Hz only because the caller says so.
    policy = _FaultyPolicy(control_hz=20.0)
    with pytest.warns(UserWarning, match="trained at control_hz=20 but the env runs at control_hz=10"):
        result = evaluate(policy, num_episodes=2, batch_size=2, env_config=PHYSICS, num_steps=NUM_STEPS,
                          out_dir=tmp_path, allow_control_hz_mismatch=True)
    rows = [(r["nonfinite_actions"], r["clipped_actions"]) for r in result.episodes]
    assert rows == [(1, 2), (0, 1)]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert (summary["nonfinite_actions"], summary["clipped_actions"]) == (1, 3)
    assert summary["episodes_with_nonfinite_actions"] == 1
    assert "nonfinite_actions" in result.table().splitlines()[0]
    header, _, line = format_rate_table({"faulty": result}).splitlines()
    assert header.split()[-2:] == ["non-finite", "clipped"] and line.split()[-2:] == ["1", "3"]


def test_action_faults_follow_the_envs_conversion():
    from jaxact.sim.evaluate import action_faults

    home = np.asarray(so101.HOME_LEROBOT, np.float32)
    low = home.copy()
    low[5] = -1.0  # gripper: below its closed end, 0
    actions = np.stack([home, low, home + np.float32(1e3), np.full(6, np.inf, np.float32)])
    faults = action_faults(actions[:, None])  # (T=4, B=1, 6)
    assert faults["nonfinite_actions"].tolist() == [1] and faults["clipped_actions"].tolist() == [2]


def test_a_policy_trained_at_another_rate_is_refused_unless_allowed():
    with pytest.raises(ValueError, match=r"policy _FaultyPolicy was trained at control_hz=20 but the env runs at "
                                         r"control_hz=10; .*allow_control_hz_mismatch=True"):
        evaluate(_FaultyPolicy(control_hz=20.0), num_episodes=1, env_config=PHYSICS, num_steps=NUM_STEPS)


def test_actions_of_the_wrong_shape_name_the_policy_and_both_shapes():
    with pytest.raises(ValueError, match=r"policy _FaultyPolicy: its step returned actions of shape \(2, 7\); "
                                               r"the SO-101 env takes \(2, 6\)"):
        evaluate(_FaultyPolicy(action_dim=7), num_episodes=2, batch_size=2, env_config=PHYSICS, num_steps=NUM_STEPS)


def test_the_cli_refuses_a_control_rate_other_than_the_policys(tmp_path, capsys):
    folder = tmp_path / "bc_tiny"
    shutil.copytree(OLD_BC, folder)
    meta = json.loads((folder / "policy.json").read_text())
    (folder / "policy.json").write_text(json.dumps({**meta, "control_hz": 10.0}))
    assert main(["eval", str(folder), "--control-hz", "20", "--episodes", "1", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "trained at control_hz=10 but the env runs at control_hz=20" in err
    assert "--allow-control-hz-mismatch" in err and "Traceback" not in err
    args = [str(folder), "--control-hz", "20", "--allow-control-hz-mismatch"]
    parsed = build_parser().parse_args(["eval", *args])
    assert parsed.allow_control_hz_mismatch and parsed.control_hz == 20.0
    assert build_parser().parse_args(["eval", str(folder)]).control_hz is None  # default: the policy's rate
