#!/usr/bin/env python3
"""Stream a recorded pose-estimator sequence to posecast's GET /v1/stream and print forecasts.

Built only on the `websockets` package (PyPI) and the standard library, so that a client
posecast did not write speaks the protocol (see README.md, "Streaming"):

    python3 -m pip install websockets
    python3 examples/stream_client.py --url ws://127.0.0.1:8080/v1/stream \
        --fixture ../shared/fixtures/pose-estimators/mhformer_sample_video_3d.json --frames 60

The fixtures are H36M-17 (VideoPose3D's joint order), metres, camera axes (y down). By default
(--layout h36m-17) the frames are sent as they are, in the world frame (camera coordinates are
one): a server of the shipped models forecasts them with its H36M-17 model and answers in the
same coordinates. --layout h36m-32 sends them to a 22-joint model instead, as 32-joint frames
in the root frame: the 17 joints where the 32-joint skeleton has them, the six duplicated joints
copied from the joints they duplicate, and the nine the estimator lacks (spine base, toes, hand
ends) placed at their parent joint. That is a crude completion, enough to drive the model, not
a good one: `posecast eval-estimators` does better (reference rest-pose offsets).

One message per frame at --fps in real time, `t_ms` from the frame's index; each forecast is
printed as one line. With --lockstep, each frame that completes a history waits for its
forecast before the next is sent (a check that does not depend on the server keeping up). With --last-out, the last forecast and the POST /predict request for the
same frames are written as JSON, so a test can check the two agree.
"""

import argparse
import asyncio
import json
import math
import sys
import time

import websockets

# The 32-joint Human3.6M skeleton's joints that H36M-17's joints are, in H36M-17's order.
H36M17_IN_32 = [0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27]
# The head, printed for each forecast: its index in each layout.
HEAD = {"h36m-17": 10, "h36m-32": 15}
# Joints H36M-17 lacks, each placed at another joint: duplicates at what they duplicate,
# the rest at their parent (in index order, so a parent is always placed first).
PLACED_AT = {4: 3, 5: 3, 9: 8, 10: 8, 11: 0, 16: 13, 20: 19, 21: 19, 22: 19, 23: 19, 24: 13, 28: 27, 29: 27, 30: 27, 31: 27}


def to_32(frame17):
    joints = [None] * 32
    for i, j in enumerate(H36M17_IN_32):
        joints[j] = frame17[3 * i : 3 * i + 3]
    for j in sorted(PLACED_AT):
        joints[j] = joints[PLACED_AT[j]]
    return [v for p in joints for v in p]


async def run(args):
    with open(args.fixture) as f:
        fixture = json.load(f)
    if fixture.get("layout") != "h36m-17":
        sys.exit(f"{args.fixture}: expected an H36M-17 fixture, got layout {fixture.get('layout')!r}")
    frames = fixture["frames"][: args.frames]
    if args.layout == "h36m-32":
        frames = [to_32(fr) for fr in frames]
    frame = "world" if args.layout == "h36m-17" else "root"
    config = {
        "layout": args.layout,
        "coordinates": {"frame": frame, "units": fixture.get("units", "m"), "up": "-y"},
        "horizon_ms": args.horizon_ms,
    }
    if args.name:
        config["name"] = args.name
    headers = {"Authorization": f"Bearer {args.api_key}"} if args.api_key else None
    sent_times = []
    got = {"forecasts": 0, "errors": 0, "last": None}
    arrived = asyncio.Queue()

    async with websockets.connect(args.url, additional_headers=headers, max_size=16 << 20) as ws:
        await ws.send(json.dumps(config))
        ready = json.loads(await ws.recv())
        if "ready" not in ready:
            sys.exit(f"the config was refused: {ready}")
        print(f"ready: {json.dumps(ready['ready'])}", flush=True)

        async def receive():
            async for text in ws:
                msg = json.loads(text)
                if "error" in msg:
                    got["errors"] += 1
                    print(f"error: {msg['error']['code']}: {msg['error']['message']}", flush=True)
                    arrived.put_nowait(msg)
                    continue
                fc = msg["forecast"]
                last = fc["frames"][-1]
                # The head, at the end of the horizon.
                h = HEAD[args.layout]
                head = [round(v, 4) for v in last[3 * h : 3 * h + 3]]
                print(
                    f"forecast t_ms={msg['t_ms']:.1f}: {len(fc['frames'])} frames at {fc['fps']} fps to +{fc['horizon_ms']} ms; "
                    f"head at +{fc['horizon_ms']} ms: {head} {fc['coordinates']['units']}",
                    flush=True,
                )
                if not all(math.isfinite(v) for f in fc["frames"] for v in f):
                    sys.exit("a forecast holds a value that is not finite")
                got["forecasts"] += 1
                got["last"] = msg
                arrived.put_nowait(msg)

        receiver = asyncio.create_task(receive())
        period = 1.0 / args.fps
        start = time.monotonic()
        for k, frame in enumerate(frames):
            t_ms = round(k * 1000.0 / args.fps, 3)
            await ws.send(json.dumps({"t_ms": t_ms, "frame": frame}))
            sent_times.append(t_ms)
            if args.lockstep and t_ms - sent_times[0] >= ready["ready"]["history_ms"] - 1e-6:
                await asyncio.wait_for(arrived.get(), timeout=60)
            await asyncio.sleep(max(0.0, start + (k + 1) * period - time.monotonic()))
        # The last forecasts arrive, then the session is closed.
        await asyncio.sleep(0.5)
        await ws.close()
        await receiver

    print(f"summary: sent {len(frames)} frames, got {got['forecasts']} forecasts, {got['errors']} errors", flush=True)
    if args.last_out and got["last"] is not None:
        # The echoed t_ms is the sent one up to a float's last bit.
        t = got["last"]["t_ms"]
        n = min(range(len(sent_times)), key=lambda i: abs(sent_times[i] - t)) + 1
        request = dict(config, frames=frames[:n], timestamps_ms=sent_times[:n])
        with open(args.last_out, "w") as f:
            json.dump({"request": request, "forecast": got["last"]["forecast"]}, f)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="ws://127.0.0.1:8080/v1/stream")
    p.add_argument("--fixture", required=True, help="an H36M-17 JSON of ../shared/fixtures/pose-estimators")
    p.add_argument("--frames", type=int, default=100, help="frames to send at most")
    p.add_argument("--fps", type=float, default=25.0, help="the rate frames are sent and stamped at")
    p.add_argument("--horizon-ms", type=int, default=1000)
    p.add_argument(
        "--layout",
        choices=sorted(HEAD),
        default="h36m-17",
        help="h36m-17: the frames as they are, world frame (an H36M-17 model); h36m-32: completed to 32 joints (a 22-joint model)",
    )
    p.add_argument("--api-key")
    p.add_argument("--name", help="the session's name, to watch it by (GET /v1/stream/watch/NAME, the live page)")
    p.add_argument("--lockstep", action="store_true", help="wait for each due frame's forecast before sending the next")
    p.add_argument("--last-out", help="write the last forecast and its POST /predict request here")
    asyncio.run(run(p.parse_args()))


if __name__ == "__main__":
    main()
