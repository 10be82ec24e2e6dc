"""Example of a scripted scan: a preview scan on the simulated rig, with a live event log.

Run it from the repository root:  .venv/bin/python protocols/example_script.py
"""

from pathlib import Path
from tempfile import mkdtemp

from nlos_lab.app.scripting import SimRigSpec, open_bench, run_protocol


def log(event):
    if event.kind not in ("frame_acquired", "position_started"):
        print(f"{event.kind:>12} {event.position:3d}  {event.message}")


def main():
    out = Path(mkdtemp(prefix="nlos-example-")) / "preview.h5"
    with open_bench(SimRigSpec(scene="patch", seed=1)) as bench:
        result = run_protocol("preview", bench, out, on_event=log)
    print(f"{result.outcome.state}: {int(result.scan.acquired.sum())} positions in {out}")
    print(f"jitter rms {result.scan.jitter_s.std() * 1e12:.2f} ps")


if __name__ == "__main__":
    main()
