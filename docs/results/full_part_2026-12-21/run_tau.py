"""Part of `lilmaps demo --full` at this state: the decoder table (simple decoder, GT) and
the tau sweep without tau = 0.005 (its counting cells and the GT cell at tau 0.02)."""
import sys, time
from dataclasses import replace
from pathlib import Path
from lilmaps_cli.commands.demo import FULL, demo_grid_options, prepare_demo_scene
from lilmaps_cli.commands.evaluate import run_ablation_cli

def main() -> None:
    out = Path("/work/fullrun")
    t0 = time.time()
    scene = prepare_demo_scene(out, FULL)
    print(f"scene ready after {time.time() - t0:.0f} s", flush=True)
    opts = replace(demo_grid_options(FULL), inputs=("encoder",), updates=("none", "ema", "mean"),
                   baselines=(), sweep_inputs=("gt", "encoder"), decoders=False,
                   taus=(0.01, 0.02, 0.05, 0.1))
    run_ablation_cli([scene], out / "ablation_full_part", opts, jobs=2)
    print(f"done after {time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
