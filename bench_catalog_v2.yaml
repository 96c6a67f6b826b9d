# Benchmark catalog on SynthHDD v2 for the default model (`mobile` + placebo), sized so that
# three training seeds fit in about 1.5 h on a 2-core machine (bench/bench_seeds.py runs it per
# seed; README "Benchmark results"). 78 sessions of 60 s at 320x180: 24 train, 6 val, 48 test.
# v2 puts a bystander nearer than the cause of a stop (README "SynthHDD v1 and v2"), so
# proximity is not the answer by construction. Training runs 60 + 300 steps (the demo: 60 + 150).
store: ./cache_bench_v2

sources:
  bench:
    kind: synth
    recipe: v2
    sessions: 78
    seed: 11
    size: [320, 180]
    fps: 10
    duration: 60
    test_fraction: 0.615        # round(78 * 0.615) = 48 test sessions
    val_fraction: 0.077         # round(78 * 0.077) = 6 val sessions; 24 train

stages:
  frames:       {params: {fps: 3, perception_size: [320, 180], model_size: [224, 224], track_fps: 10}}
  labels:       {params: {label_offset: 0}}
  tracks:       {backend: sim, device: cpu, params: {track_fps: 10}}
  segmentation: {backend: sim}
  depth:        {backend: sim, device: cpu}
  unproject:    {params: {position: auto}}
  graphs:       {params: {top_k: 20}}
  train:        {device: cpu, params: {config: mobile, augment: placebo, stage2_iters: 300}}
  score:        {device: cpu, params: {windows: test2, frame_stride: 30}}   # + every 30th window (10 s): frame-level metrics
  evaluate:     {params: {}}
