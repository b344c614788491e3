"""`mpp render STORE --scenario ID --out FILE`: replay a logged scenario top-down as a video or picture."""

from __future__ import annotations

import argparse
import sys
import time


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "render",
        help="replay a logged scenario top-down into a .mp4/.gif video or a .png picture",
        description="Replays the logged scenario from its first to its last step, following the sdc (drawn as "
        "the controlled agent, red) with its logged path ahead as the route; a .png gets the current step. "
        ".mp4 needs an ffmpeg backend (imageio-ffmpeg); .gif always works.",
    )
    p.add_argument("store", metavar="STORE", help="a store folder, or `default` for the embedded dataset")
    p.add_argument("--scenario", default=None, help="scenario id (or index) in the store (default: the first)")
    p.add_argument("--out", required=True, help="output file: .mp4, .gif or .png")
    p.add_argument("--fps", type=float, default=10.0, help="frames per second of the video (default 10: real time)")
    p.add_argument("--size", type=int, default=512, help="frame width and height in pixels (default 512)")
    p.add_argument("--view", type=float, default=80.0, help="width of the view in metres (default 80)")
    p.set_defaults(func=run_render)


def run_render(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mpp_env.cli.demo_job import pick_scenario
    from mpp_env.data.store import ScenarioStore, StoreError
    from mpp_env.visualization.render import log_replay_frames
    from mpp_env.visualization.video import (
        FFMPEG_EXTENSIONS,
        GIF_EXTENSIONS,
        PICTURE_EXTENSIONS,
        VideoBackendError,
        save_picture,
        write_video,
    )

    out = Path(args.out)
    ext = out.suffix.lower()
    if ext not in GIF_EXTENSIONS + FFMPEG_EXTENSIONS + PICTURE_EXTENSIONS:
        print(f"mpp render: {out}: extension must be .mp4, .gif or .png", file=sys.stderr)
        return 2
    if args.size < 16 or not args.view > 0 or not args.fps > 0:
        print("mpp render: --size must be at least 16, --view and --fps positive", file=sys.stderr)
        return 2
    try:
        scenario = pick_scenario(ScenarioStore(args.store), args.scenario)
    except (StoreError, KeyError) as e:
        print(f"mpp render: {e.args[0] if isinstance(e, KeyError) else e}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    size = dict(width=args.size, height=args.size, view_size_m=args.view)
    try:
        if ext in PICTURE_EXTENSIONS:
            step = scenario.current_index
            frame = next(log_replay_frames(scenario, steps=range(step, step + 1), **size))
            save_picture(frame, out)
            count = 1
        else:
            frames = list(log_replay_frames(scenario, **size))
            render_s = time.perf_counter() - start
            write_video(frames, out, fps=args.fps)
            count = len(frames)
            print(f"rendered {count} frames in {render_s:.2f} s ({count / max(render_s, 1e-9):.0f} frames/s)")
    except VideoBackendError as e:
        print(f"mpp render: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({count} frame{'s' * (count != 1)} of scenario {scenario.scenario_id!r}, "
          f"{time.perf_counter() - start:.2f} s)")
    return 0
