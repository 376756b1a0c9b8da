"""Real-time factor of the simulator on the paper's two-rotation protocol.

Run ``python -m usacq.sim.timing [--scene phantom_5] [--probe linear] [--repeat 3]``.
Prints one JSON object: simulated time, wall and CPU time of the best repeat and
the real-time factors (simulated seconds per wall / CPU second).

The protocol (Jiang et al. 2021, Sec. V-C): enter force mode at 5 N, move to the
start of the out-of-plane range, rotate 25 deg about ``x_tcp`` at 0.025 rad/s,
move back onto the normal, move to the start of the in-plane range, rotate 25 deg
about ``y_tcp`` at 0.025 rad/s; both streams are drained after each rotation.
Not a test: the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

from usacq.sim.world import SimWorld

__all__ = ["main", "run_protocol"]


def run_protocol(
    scene: str = "phantom_5", probe: str = "linear", seed: int = 0
) -> dict[str, float]:
    """Run the protocol once; returns simulated, wall and CPU seconds and sample counts."""
    w0, c0 = time.perf_counter(), time.process_time()
    world = SimWorld.create(
        scene, probe, seed, tilt_in=math.radians(5.0), tilt_out=math.radians(-10.0)
    )
    robot, sensor = world.robot, world.sensor
    setup = time.perf_counter() - w0
    w1, c1 = time.perf_counter(), time.process_time()
    t_start = robot.now()
    robot.enter_force_mode(5.0)
    poses = wrenches = 0
    # out-of-plane: offsets -10 deg now; range [-12.5, +12.5] deg about the normal
    robot.rotate("x", math.radians(-2.5), 0.05)
    robot.drain_poses(), sensor.drain()
    robot.rotate("x", math.radians(25.0), 0.025)
    poses += len(robot.drain_poses())
    wrenches += len(sensor.drain())
    robot.rotate("x", math.radians(-12.5), 0.05)  # onto the (true) out-of-plane normal
    # in-plane: offset +5 deg; range [+12.5, -12.5]
    robot.rotate("y", math.radians(7.5), 0.05)
    robot.drain_poses(), sensor.drain()
    robot.rotate("y", math.radians(-25.0), 0.025)
    poses += len(robot.drain_poses())
    wrenches += len(sensor.drain())
    sim = robot.now() - t_start
    wall = time.perf_counter() - w1
    cpu = time.process_time() - c1
    return {
        "simulated_s": sim,
        "wall_s": wall,
        "cpu_s": cpu,
        "setup_wall_s": setup,
        "setup_cpu_s": time.process_time() - c0 - cpu,
        "pose_samples": float(poses),
        "wrench_samples": float(wrenches),
    }


def main(argv: list[str] | None = None) -> int:
    """Command line entry: run the protocol ``--repeat`` times and print JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="phantom_5")
    ap.add_argument("--probe", default="linear", choices=("linear", "convex"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    runs = [run_protocol(args.scene, args.probe, seed=i) for i in range(max(1, args.repeat))]
    best = min(runs, key=lambda r: r["wall_s"])
    out = {
        "scene": args.scene,
        "probe": args.probe,
        **best,
        "realtime_factor_wall": best["simulated_s"] / best["wall_s"],
        "realtime_factor_cpu": best["simulated_s"] / min(r["cpu_s"] for r in runs),
        "repeats": len(runs),
        "load_average_1min": os.getloadavg()[0],
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
