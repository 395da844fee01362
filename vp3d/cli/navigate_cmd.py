"""``vp3d navigate``: one navigation, a progress line per loop, the episode record, a video."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vp3d.errors import InputError
from vp3d.jsonfile import write_text_atomic

__all__ = ["register"]


def _resolve_target(args: argparse.Namespace):
    from vp3d.cli.phantom_cmd import resolve_phantom

    phantom = resolve_phantom(args.phantom)
    if args.task is not None:
        if args.task not in phantom.tasks:
            raise InputError(f"no task {args.task} (the phantom has "
                             f"{', '.join(map(str, sorted(phantom.tasks))) or 'none'})",
                             field="--task")
        return phantom, args.task, phantom.task(args.task).target
    if args.target is None:
        raise InputError("give --task K, or --target NAME with --phantom", field="--target")
    if args.target not in phantom.targets:
        raise InputError(f"unknown target {args.target!r} (known: "
                         f"{', '.join(sorted(phantom.targets))})", field="--target")
    return phantom, None, args.target


def _run(args: argparse.Namespace) -> int:
    from vp3d.cli.registry import check_method

    check_method(args.method)
    if args.video:
        from vp3d.cli.video import check_video_path

        check_video_path(args.video)
    if args.json and not Path(args.json).parent.exists():
        raise InputError(f"folder {Path(args.json).parent} does not exist", field="--json")
    if args.max_loops < 1:
        raise InputError(f"must be at least 1, got {args.max_loops}", field="--max-loops")
    phantom, task, target = _resolve_target(args)
    if args.backend != "sim":
        from vp3d.cli.remote import navigate_remote

        record = navigate_remote(args, phantom, task, target)
    else:
        record = _navigate_sim(args, phantom, task, target)
    line = record.to_json()
    if args.json:
        write_text_atomic(args.json, line + "\n")
    verdict = "SUCCESS" if record.success else "FAILED"
    print(f"{verdict}: {record.method} on {phantom.name} / {target}: {record.loops} loops, "
          f"final error {record.final_error_mm:.1f} mm ({record.stop_reason})"
          + (f"; {record.error}" if record.error else ""))
    if args.json:
        print(f"-> {args.json}")
    return 0 if record.success else 1


def _navigate_sim(args: argparse.Namespace, phantom, task, target):
    import numpy as np

    from vp3d.cli.harness import HarnessConfig, make_world, run_episode
    from vp3d.cli.registry import make_method, preop_map

    config = HarnessConfig(world=args.world, max_loops=args.max_loops)
    world = make_world(phantom, task, args.seed, args.world)
    method = make_method(args.method, args.seed)
    video = None
    if args.video:
        from vp3d.cli.video import VideoWriter

        video = VideoWriter(args.video, phantom.tree, world.camera, phantom.route(target),
                            phantom.target_mm(target))
    target_mm = phantom.target_mm(target)

    def on_loop(k: int, info: dict) -> None:
        action = info["action"]
        est = action.estimated_tip_mm
        err = float(np.linalg.norm(info["truth_tip_mm"] - target_mm))
        ms = sum(action.timings_ms.values())
        print(f"loop {k + 1:4d}  cmd {action.translate_mm:+6.1f} mm {action.rotate_deg:+6.1f} deg"
              f"  estimate {'lost' if est is None else 'ok  '}  true error {err:6.1f} mm"
              f"  compute {ms:6.1f} ms", flush=True)
        if video is not None:
            tracker = getattr(method, "tracker", None)
            video.add(k, info["frame"].image, None if tracker is None else tracker.tip_px,
                      est, info["truth_tip_mm"])

    try:
        record = run_episode(phantom, task, target, method, args.seed, config, world=world,
                             tree=preop_map(phantom, args.method), on_loop=on_loop)
    finally:
        world.close()
    if video is not None and video.images:
        print(f"-> {video.save()}", file=sys.stderr)
    return record


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("navigate", help="one autonomous navigation (progress, record, video)")
    p.add_argument("--task", type=int, help="task number of the phantom (1-5 by default)")
    p.add_argument("--phantom", default="default", help="'default' or a phantom folder")
    p.add_argument("--target", help="target name (with --phantom, instead of --task)")
    p.add_argument("--method", default="vp3d",
                   help="vp3d, vp3d-plus, rl, operator, or package.module:factory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the episode record (one JSON line) here")
    p.add_argument("--video", help="write a video (.gif or .mp4) like the paper's Figure 5")
    p.add_argument("--backend", default="sim",
                   help="sim (in process) or ws://HOST:PORT (rosbridge, e.g. vp3d serve-sim)")
    p.add_argument("--ros-config", help="RosConfig JSON for a ws:// backend")
    p.add_argument("--world", choices=("sim", "kinematic"), default="sim",
                   help="with --backend sim: the PyBullet simulator or the kinematic test fake")
    p.add_argument("--max-loops", type=int, default=200)
    p.set_defaults(run=_run)
