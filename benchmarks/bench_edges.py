"""Edge images per second at 346x260 on CPU: Ev-ReconNet-C and the Canny baseline.

Same input for every method in one run: the input of the shipped ``evreconnet-c``
(346x260; its polarity tensor, OFF and ON counts of 6 time bins) of ``--events`` random
events in a 0.2 s window,
and a uint8 intensity frame of the same size (a smoothed random scene). Measured,
on one core (torch, OpenCV and numba single-threaded, the process pinned to one
CPU):

- ``evreconnet-c`` (the shipped architecture, widths 8, 16, 32, 64 and twelve input
  channels; random weights, which do not change the speed), batch 1 and batch ``--batch``: eager torch in inference mode,
  the eager model in channels-last memory layout, TorchScript (traced and frozen)
  and ``torch.compile`` (inductor; skipped with the reason when it fails). Every
  variant's output is checked against eager before timing;
- end to end for one image: the network's input from the events (evvpr.represent) plus
  the network as ``evvpr edges`` runs it (``UNetReconstructor``: channels-last), and the
  same flip-averaged (``--flip-average``, two passes);
- ``canny-aps`` (scikit-image Canny, evvpr's definition) and its peer, OpenCV's
  ``cv2.Canny`` on the same frame (a different detector implementation; its speed
  is what a user choosing OpenCV would get).

Each timing is the median of ``--repeat`` runs after one warm-up, in CPU seconds of
the process (robust to other processes sharing the machine); median wall times are
recorded too. Results go to ``bench_edges.json`` next to this script.

Usage::

    uv run python benchmarks/bench_edges.py [--events 1000000] [--batch 8] [--repeat 7]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import argument_parser, measure, pin_one_core, write_report  # noqa: E402

HEIGHT, WIDTH = 260, 346


def main() -> None:
    parser = argument_parser(__file__, __doc__)
    parser.add_argument("--events", type=int, default=1_000_000)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile (slow to build)")
    args = parser.parse_args()
    pin_one_core()

    import cv2
    import torch

    from evvpr.edges.canny import CannyAps
    from evvpr.edges.registry import UNetReconstructor, load_reconstructor
    from evvpr.edges.unet import build_unet, count_parameters, macs
    from evvpr.events import Events, SensorSize

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    size = SensorSize(HEIGHT, WIDTH)
    n = args.events
    t = np.sort(rng.integers(900_000, 1_100_000, n))
    events = Events.from_arrays(t, rng.integers(0, WIDTH, n), rng.integers(0, HEIGHT, n), rng.integers(0, 2, n), size)
    shipped = load_reconstructor("evreconnet-c")
    arch, kind = shipped.model.config, shipped.input.kind
    spec = shipped.input.replace(dt_us=100_000)  # the network's input of the whole 0.2 s window

    def network_input():
        return spec.represent(events, 1_000_000)

    image = network_input()
    frame = cv2.GaussianBlur((rng.random((HEIGHT, WIDTH)) * 255).astype(np.uint8), (0, 0), 3)

    model = build_unet(arch, seed=0).eval()
    x1 = torch.from_numpy(image)[None].contiguous()
    xb = x1.repeat(args.batch, 1, 1, 1)
    results: dict[str, dict] = {}

    def record(name: str, fn: Callable[[], object], images: int) -> None:
        timing = measure(fn, repeat=args.repeat, clock="cpu")
        results[name] = row = timing.row(name, images=images, images_per_s=images / timing.cpu_s)
        print(f"{name:40s} {row['images_per_s']:8.2f} images/s  (cpu {timing.cpu_s * 1e3:8.1f} ms, "
              f"wall {timing.wall_s * 1e3:8.1f} ms)", flush=True)

    with torch.inference_mode():
        reference_1, reference_b = model(x1), model(xb)

        def eager(x):
            with torch.inference_mode():
                return model(x)

        record("evreconnet-c eager, batch 1", lambda: eager(x1), 1)
        record(f"evreconnet-c eager, batch {args.batch}", lambda: eager(xb), args.batch)

        model_cl = build_unet(arch, seed=0).eval().to(memory_format=torch.channels_last)
        x1_cl, xb_cl = x1.to(memory_format=torch.channels_last), xb.to(memory_format=torch.channels_last)
        torch.testing.assert_close(model_cl(x1_cl), reference_1, rtol=1e-4, atol=1e-4)

        def eager_cl(x):
            with torch.inference_mode():
                return model_cl(x)

        record("evreconnet-c channels-last, batch 1", lambda: eager_cl(x1_cl), 1)
        record(f"evreconnet-c channels-last, batch {args.batch}", lambda: eager_cl(xb_cl), args.batch)

    with torch.no_grad():
        scripted = torch.jit.freeze(torch.jit.trace(model, x1, check_trace=False))
        scripted_b = torch.jit.freeze(torch.jit.trace(model, xb, check_trace=False))
        torch.testing.assert_close(scripted(x1), reference_1, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(scripted_b(xb), reference_b, rtol=1e-4, atol=1e-4)

    def run_scripted(fn, x):
        with torch.no_grad():
            return fn(x)

    record("evreconnet-c TorchScript, batch 1", lambda: run_scripted(scripted, x1), 1)
    record(f"evreconnet-c TorchScript, batch {args.batch}", lambda: run_scripted(scripted_b, xb), args.batch)

    compile_note = None
    if args.no_compile:
        compile_note = "skipped (--no-compile)"
    else:
        try:
            compiled = torch.compile(model, dynamic=False)
            with torch.no_grad():
                torch.testing.assert_close(compiled(x1), reference_1, rtol=1e-4, atol=1e-4)
                torch.testing.assert_close(compiled(xb), reference_b, rtol=1e-4, atol=1e-4)

            def run_compiled(x):
                with torch.no_grad():
                    return compiled(x)

            record("evreconnet-c torch.compile, batch 1", lambda: run_compiled(x1), 1)
            record(f"evreconnet-c torch.compile, batch {args.batch}", lambda: run_compiled(xb), args.batch)
        except Exception as exc:  # noqa: BLE001 - record why, keep the other numbers
            compile_note = f"failed: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}"
            print(f"torch.compile {compile_note}")

    single = UNetReconstructor(build_unet(arch, seed=0), input=spec)  # what evvpr edges runs: channels-last inside
    record(f"{kind.replace('_', ' ')} + evreconnet-c (evvpr edges), batch 1", lambda: single(network_input()[None]), 1)
    flipped = UNetReconstructor(build_unet(arch, seed=0), input=spec, flip_average=True)
    record("evreconnet-c flip-averaged (evvpr edges --flip-average), batch 1", lambda: flipped(image[None]), 1)

    canny = CannyAps()
    frames_b = np.repeat(frame[None], args.batch, axis=0)
    record("canny-aps (scikit-image), batch 1", lambda: canny(frame[None]), 1)
    record(f"canny-aps (scikit-image), batch {args.batch}", lambda: canny(frames_b), args.batch)
    record("peer: cv2.Canny (OpenCV), batch 1", lambda: cv2.Canny(frame, 50, 150), 1)

    base = "evreconnet-c eager, batch 1"
    speed = {name: r["images_per_s"] / results[base]["images_per_s"] for name, r in results.items()
             if name.startswith("evreconnet-c")}
    speed["canny-aps / cv2.Canny"] = (
        results["canny-aps (scikit-image), batch 1"]["images_per_s"]
        / results["peer: cv2.Canny (OpenCV), batch 1"]["images_per_s"]
    )
    print("\nspeed relative to eager batch 1:")
    for name, ratio in speed.items():
        print(f"  {name:40s} x{ratio:.2f}")
    ratios = {(name if name.startswith("canny") else f"{name} / {base}"): r for name, r in speed.items()}

    write_report(
        args.out, Path(__file__).stem, packages=("torch", "opencv-python-headless", "scikit-image", "numba"),
        input={
            "height": HEIGHT,
            "width": WIDTH,
            "events_in_window": n,
            "batch": args.batch,
            "threads": 1,
            "repeat": args.repeat,
            "model": {**arch.to_dict(), "input_kind": kind, "parameters": count_parameters(model),
                      "macs_per_image": macs(model.config, HEIGHT, WIDTH)},
        },
        results=list(results.values()),
        ratios=ratios,
        notes={"torch_compile": compile_note or "ok"},
    )


if __name__ == "__main__":
    main()
