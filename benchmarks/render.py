"""Renderer throughput on the SO-101 scene: worlds x cameras images per second; prints one JSON line.

    python benchmarks/render.py --worlds 1 16 --height 96 --width 128 [--no-shadows] [--repeats 5]
                                [--pixels-per-pass 4096] [--supersample 1]

On a GPU try --worlds 1 64 256 1024 4096. "world_frames_per_s" counts worlds rendered per second, each with
both cameras, i.e. the renderer's share of env-steps/s.

Each world gets its own arm pose (random joint angles) and light; both cameras (top, wrist) are rendered per
world under one jit(vmap(...)). Timing excludes compilation and includes device synchronisation.
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxact.sim import render, so101


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--no-shadows", action="store_true")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--pixels-per-pass", type=int, default=render.DEFAULT_PIXELS_PER_PASS,
                        help="rays traced per lax.map pass (0: all at once)")
    parser.add_argument("--supersample", type=int, default=1)
    args = parser.parse_args()

    model = so101.load_model()
    scene = render.RenderScene.from_model(model, groups=so101.RENDER_GEOM_GROUPS)
    light = render.Light.from_model(model)
    cams = [model.camera(c).id for c in so101.CAMERA_NAMES]
    rng = np.random.default_rng(0)
    shadows = not args.no_shadows

    def render_world(geom_xpos, geom_xmat, cam_xpos, cam_xmat, light):
        return jnp.stack([render.render_camera(scene, geom_xpos, geom_xmat, cam_xpos[c], cam_xmat[c],
                                               fovy_deg=model.cam_fovy[c], height=args.height, width=args.width,
                                               light=light, shadows=shadows, supersample=args.supersample,
                                               pixels_per_pass=args.pixels_per_pass or None) for c in cams])

    batched = jax.jit(jax.vmap(render_world))
    results = []
    for num_worlds in args.worlds:
        poses = []
        data = mujoco.MjData(model)
        for _ in range(num_worlds):
            data.qpos[: so101.NUM_JOINTS] = rng.uniform(so101.JOINT_LOWER_RAD, so101.JOINT_UPPER_RAD) * 0.5
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            poses.append((data.geom_xpos.copy(), data.geom_xmat.reshape(-1, 3, 3).copy(), data.cam_xpos.copy(),
                          data.cam_xmat.reshape(-1, 3, 3).copy()))
        inputs = [jnp.asarray(np.stack(x)) for x in zip(*poses)]
        lights = jax.tree.map(lambda x: jnp.broadcast_to(x, (num_worlds,) + x.shape), light)
        t0 = time.perf_counter()
        batched(*inputs, lights).block_until_ready()
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            batched(*inputs, lights).block_until_ready()
            times.append(time.perf_counter() - t0)
        best = min(times)
        results.append({"worlds": num_worlds, "compile_s": round(compile_s, 2), "step_s": round(best, 5),
                        "world_frames_per_s": round(num_worlds / best, 1)})
    print(json.dumps({"benchmark": "render", "device": str(jax.devices()[0]), "scene_geoms_drawn": scene.num_drawn,
                      "cameras": len(cams), "height": args.height, "width": args.width, "shadows": shadows,
                      "pixels_per_pass": args.pixels_per_pass, "supersample": args.supersample,
                      "results": results}))


if __name__ == "__main__":
    main()
