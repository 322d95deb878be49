"""Parts of `lilmaps demo --full` at this state, on the scene the demo prepares, two cells
at a time (the other rows were measured before):

- ``python run.py enc``: the decoder table (simple decoder, GT) and the three ENC updates;
- ``python run.py tau``: the tau sweep without tau = 0.005 (its counting cells and the GT
  cell at tau 0.02), into the same output folder.
"""
import sys
import time
from dataclasses import replace
from pathlib import Path

from lilmaps_cli.commands.demo import FULL, demo_grid_options, prepare_demo_scene
from lilmaps_cli.commands.evaluate import run_ablation_cli

PARTS = {
    "enc": {"sweep_inputs": (), "decoders": True},
    "tau": {"sweep_inputs": ("gt", "encoder"), "decoders": False,
            "taus": (0.01, 0.02, 0.05, 0.1)},
}


def main(part: str) -> None:
    out = Path("/work/fullrun")
    t0 = time.time()
    scene = prepare_demo_scene(out, FULL)
    print(f"scene ready after {time.time() - t0:.0f} s", flush=True)
    opts = replace(demo_grid_options(FULL), inputs=("encoder",), updates=("none", "ema", "mean"),
                   baselines=(), **PARTS[part])
    run_ablation_cli([scene], out / "ablation_full_part", opts, jobs=2)
    print(f"done after {time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
