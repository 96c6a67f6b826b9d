"""Scoring speed of the single-shot risk head against DROID's causal inference, side by side.

Per window (T = 20 frames at 224 px, `mobile` config with the head, random weights: speed does
not depend on them), N tracklets present (bench_score.py's `make_window`: static 30 px boxes, a
node in `--present` frames), median seconds over `--reps` after one warm-up:

- single_shot: one forward of the window (B = 1), which gives P(go) and every node's risk;
- causal_auto: causal inference as the score stage runs it on CPU for this model
  (stages/scoring/droid.py `intervention_scorer` "auto": the per-frame path, a fresh frame
  cache per window, so a window is scored cold), placebos off;
- causal_batched: the 1 + N rows through the whole model, `--chunk` rows per forward.

Speed-up = causal seconds / single-shot seconds.  In the score stage consecutive windows of
a clip share 19 of 20 frames and the per-frame path computes each frame once per clip, which
helps both; this bench times one window alone.

    .venv/bin/python bench/bench_single_shot.py
    .venv/bin/python bench/bench_single_shot.py --tracks 5 10 20 --present 20 5 --threads 2
"""
from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torch  # noqa: E402

from bench_score import make_window, timed  # noqa: E402
from stages.driver_model.config import ModelConfig  # noqa: E402
from stages.driver_model.model import build_model  # noqa: E402
from stages.scoring.droid import intervention_scorer, score_window_batched  # noqa: E402


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, nargs="+", default=[10])
    ap.add_argument("--present", type=int, nargs="+", default=[20, 5], help="frames each tracklet is a node in")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--chunk", type=int, default=8)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = ModelConfig.mobile(single_shot=True)
    model = build_model(cfg).eval()
    print(f"config mobile + single_shot, {cfg.input_size} px, T={cfg.frames}, CPU threads {torch.get_num_threads()}; "
          f"median s per window over {args.reps} reps")
    print(f"{'tracks':>6} {'present':>7} {'single_shot_s':>13} {'causal_auto_s':>13} {'causal_batched_s':>16} "
          f"{'speedup_auto':>12} {'speedup_batched':>15}")
    for n in args.tracks:
        for present in args.present:
            window = make_window(cfg, n, present=present)

            def single():
                with torch.inference_mode():
                    model(window)

            def causal_auto():
                scorer = intervention_scorer(model, "auto", "cpu", args.chunk)   # a fresh frame cache: cold
                scorer.score_window(model, window, "cpu", placebo=False)

            def causal_batched():
                score_window_batched(model, window, chunk_size=args.chunk, placebo=False)

            results = {}
            for name, fn in (("single", single), ("auto", causal_auto), ("batched", causal_batched)):
                fn()   # warm-up
                results[name], _ = timed(fn, args.reps, "cpu", model)
            s = results["single"]
            print(f"{n:>6} {present:>7} {s:>13.3f} {results['auto']:>13.3f} {results['batched']:>16.3f} "
                  f"{results['auto'] / s:>12.1f} {results['batched'] / s:>15.1f}", flush=True)


if __name__ == "__main__":
    main()
