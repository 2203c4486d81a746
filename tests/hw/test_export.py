"""Policy bundles: a tiny ACT exported and loaded in a process without the training code gives the same outputs;
the execution state (queue, ensembling, EMA) matches the source policy's; bad bundles fail naming the file."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.features import CAMERA_TOP, CAMERA_WRIST, OBS_STATE
from jaxact.hw import PolicyBundleError, export_policy, load_policy
from jaxact.hw.export import exported_from_policy
from jaxact.models.policy import Execution, Policy, PolicySpec

TINY06 = Path(__file__).resolve().parents[1] / "fixtures" / "act" / "lerobot06_tiny" / "pretrained_model"
ROOT = Path(__file__).resolve().parents[2]


def observations(policy_sizes, steps, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        obs = {OBS_STATE: rng.normal(0, 30, size=(1, 6)).astype(np.float32)}
        for key, (h, w) in policy_sizes.items():
            obs[key] = rng.integers(0, 256, size=(1, h, w, 3), dtype=np.uint8)
        out.append(obs)
    return out


@pytest.fixture(scope="module")
def tiny_act():
    from jaxact.models import lerobot_io

    policy = lerobot_io.load_lerobot(TINY06)  # dim 64, chunk 10, top 48x64, wrist 32x48
    return policy.with_execution(Execution(n_action_steps=4))


@pytest.fixture(scope="module")
def bundle(tiny_act, tmp_path_factory):
    return export_policy(tiny_act, tmp_path_factory.mktemp("export") / "act_bundle", control_hz=15)


def test_bundle_records_what_the_robot_side_needs(bundle):
    meta = json.loads((bundle / "bundle.json").read_text())
    assert meta["model_type"] == "act" and meta["control_hz"] == 15.0 and meta["chunk_size"] == 10
    assert meta["image_sizes"] == {CAMERA_TOP: [48, 64], CAMERA_WRIST: [32, 48]}
    assert (meta["state_dim"], meta["action_dim"], meta["batch_size"]) == (6, 6, 1)
    assert meta["execution"] == {"n_action_steps": 4, "temporal_ensemble_coeff": None, "ema_alpha": None}
    assert meta["model_config"]["dim_model"] == 64
    stats = json.loads((bundle / "norm_stats.json").read_text())
    assert set(stats) >= {OBS_STATE, "action"} and len(stats[OBS_STATE]["mean"]) == 6


def test_loaded_bundle_matches_the_source_policy_in_a_process_without_training_code(tiny_act, bundle, tmp_path):
    sizes = {CAMERA_TOP: (48, 64), CAMERA_WRIST: (32, 48)}
    steps = observations(sizes, 6)
    chunks = {t: tiny_act.predict_chunk(steps[t]) for t in (0, 4)}  # the queue (4 steps) refills at ticks 0 and 4
    expected_actions = np.concatenate([chunks[t - t % 4][:, t % 4] for t in range(6)])
    expected_chunk = chunks[0]
    np.savez(tmp_path / "case.npz", expected_actions=expected_actions, expected_chunk=expected_chunk,
             **{f"{i}/{k}": v for i, o in enumerate(steps) for k, v in o.items()})
    script = textwrap.dedent(f"""
        import sys
        import numpy as np
        from jaxact.hw import load_policy
        policy = load_policy({str(bundle)!r})
        case = np.load({str(tmp_path / "case.npz")!r})
        steps = [{{k.split("/", 1)[1]: case[k] for k in case.files if k.startswith(f"{{i}}/")}} for i in range(6)]
        np.testing.assert_array_equal(policy.predict_chunk(steps[0]), case["expected_chunk"])
        policy.reset()
        actions = np.concatenate([policy.select_action(o) for o in steps])
        np.testing.assert_array_equal(actions, case["expected_actions"])
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("flax", "optax", "orbax")
                        or m.startswith("jaxact.models"))
        assert not loaded, loaded
        print("ok", policy.control_hz, policy.image_sizes)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          cwd=ROOT, env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.startswith("ok 15.0")


def clock_policy(execution, chunk_size=5):
    """Chunk predicted from state s: action j = 10 * s + j (both dims, the second + 0.5)."""

    def chunk_fn(params, obs):
        offsets = jnp.arange(chunk_size, dtype=jnp.float32)
        chunk = params["scale"] * (10.0 * obs[OBS_STATE][:, :1] + offsets[None, :])
        return jnp.stack([chunk, chunk + 0.5], axis=-1)

    spec = PolicySpec(image_keys=(CAMERA_TOP,), state_dim=2, action_dim=2, chunk_size=chunk_size)
    return Policy(chunk_fn, {"scale": jnp.float32(1.0)}, spec, execution)


@pytest.mark.parametrize("execution", [
    Execution(n_action_steps=3),
    Execution(n_action_steps=1, temporal_ensemble_coeff=0.3),
    Execution(n_action_steps=2, ema_alpha=0.5),
    Execution(n_action_steps=1, temporal_ensemble_coeff=0.01, ema_alpha=0.25),
])
def test_exported_execution_is_the_policys_own(execution):
    policy = clock_policy(execution)
    exported = exported_from_policy(policy, image_sizes={CAMERA_TOP: (4, 4)}, control_hz=10)
    rng = np.random.default_rng(1)
    steps = [{OBS_STATE: rng.normal(size=(1, 2)).astype(np.float32),
              CAMERA_TOP: np.zeros((1, 4, 4, 3), np.uint8)} for _ in range(11)]
    for episode in range(2):  # reset() starts over in both
        policy.reset()
        exported.reset()
        expected = [policy.select_action(o) for o in steps]
        got = [exported.select_action(o) for o in steps]
        np.testing.assert_array_equal(np.concatenate(got), np.concatenate(expected))


def test_a_restart_takes_the_given_chunk_at_once_and_keeps_the_ema():
    exported = exported_from_policy(clock_policy(Execution(n_action_steps=4, ema_alpha=0.5)),
                                    image_sizes={CAMERA_TOP: (4, 4)})
    first = np.arange(10, dtype=np.float32).reshape(1, 5, 2)
    second = first + 100
    state = exported.initial_state()
    action, state = exported.execute(state, first)
    np.testing.assert_array_equal(action, first[:, 0])  # the first action of an episode passes the EMA
    action, state = exported.execute(state, second)  # the queue still holds `first`: not read
    np.testing.assert_array_equal(action, 0.5 * first[:, 1] + 0.5 * first[:, 0])
    previous = np.asarray(action)
    action, state = exported.execute(state, second, restart=True)
    np.testing.assert_array_equal(action, 0.5 * second[:, 0] + 0.5 * previous)


def test_bad_bundles_and_observations_fail_naming_the_file_or_key(tiny_act, bundle, tmp_path):
    with pytest.raises(PolicyBundleError, match="already exists"):
        export_policy(tiny_act, bundle)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("mine")
    with pytest.raises(PolicyBundleError, match="holds no bundle.json"):
        export_policy(tiny_act, tmp_path / "other", overwrite=True)
    assert (tmp_path / "other" / "keep.txt").read_text() == "mine"
    with pytest.raises(PolicyBundleError, match="image_sizes names cameras"):
        export_policy(tiny_act, tmp_path / "b", image_sizes={"observation.images.side": (8, 8)})

    broken = tmp_path / "broken"
    broken.mkdir()
    for file in bundle.iterdir():
        (broken / file.name).write_bytes(file.read_bytes())
    params = broken / "params.safetensors"
    params.write_bytes(params.read_bytes()[:-8])
    with pytest.raises(PolicyBundleError, match=r"params.safetensors: SHA-256 differs"):
        load_policy(broken)
    with pytest.raises(PolicyBundleError, match=r"params.safetensors: cannot read"):
        load_policy(broken, verify=False)
    params.write_bytes((bundle / "params.safetensors").read_bytes())
    (broken / "chunk.jaxexport").unlink()
    with pytest.raises(PolicyBundleError, match=r"chunk.jaxexport: missing"):
        load_policy(broken)
    with pytest.raises(PolicyBundleError, match="not a folder"):
        load_policy(tmp_path / "nothing")

    policy = load_policy(bundle)
    obs = observations({CAMERA_TOP: (48, 64), CAMERA_WRIST: (32, 48)}, 1)[0]
    with pytest.raises(PolicyBundleError, match=r"observation\['observation.images.wrist'\] is uint8 \(1, 48, 64, 3\)"):
        policy.predict_chunk({**obs, CAMERA_WRIST: obs[CAMERA_TOP]})
    with pytest.raises(PolicyBundleError, match=r"missing \['observation.state'\]"):
        policy.predict_chunk({CAMERA_TOP: obs[CAMERA_TOP], CAMERA_WRIST: obs[CAMERA_WRIST]})


def test_jaxact_export_writes_a_bundle_from_a_lerobot_folder(tmp_path, capsys):
    from jaxact.cli import main

    assert main(["export", str(TINY06), str(tmp_path / "bundle"), "--control-hz", "15",
                 "--image-size", "wrist=24x32"]) == 0
    meta = json.loads((tmp_path / "bundle" / "bundle.json").read_text())
    assert meta["control_hz"] == 15.0 and meta["image_sizes"][CAMERA_WRIST] == [24, 32]
    assert meta["image_sizes"][CAMERA_TOP] == [48, 64] and "wrote" in capsys.readouterr().out
