# Benchmark catalog: the evaluation protocol with enough events to mean something
# (README "Evaluation protocol"; bench/bench_seeds.py runs it per training seed).
# SynthHDD v1 at 320x180: 18 train, 6 val and 200 test sessions of 60 s.  On this world
# one minute of test video yields about 1.5 congestion, 0.8 crossing-pedestrian, 0.55
# crossing-vehicle and 1.1 parked-vehicle `test2` frames, so 200 test minutes give >= 100
# frames in every scenario.  Only the test sessions cost more than the demo: perception,
# one baseline prediction per window (Test1), and interventions on the test2 / test2_mid
# frames (the dense set is not scored here: ten times the windows, not more events).
store: ./cache_bench

sources:
  bench:
    kind: synth
    sessions: 224
    seed: 11
    size: [320, 180]
    fps: 10
    duration: 60
    test_fraction: 0.893        # round(224 * 0.893) = 200 test sessions
    val_fraction: 0.027         # round(224 * 0.027) = 6 val sessions; 18 train

stages:
  frames:       {params: {fps: 3, perception_size: [320, 180], model_size: [224, 224], track_fps: 10}}   # + a 9 fps tracking series
  labels:       {params: {label_offset: 0}}
  tracks:       {backend: sim, device: cpu, params: {track_fps: 10}}   # Deep SORT at 9 fps, then stitching (README "Tracking")
  segmentation: {backend: sim}
  depth:        {backend: sim, device: cpu}
  unproject:    {params: {position: auto}}
  graphs:       {params: {top_k: 20}}
  train:        {device: cpu, params: {config: tiny}}
  score:        {device: cpu, params: {windows: test2, frame_stride: 30}}   # + every 30th window (10 s): frame-level metrics
  evaluate:     {params: {}}
