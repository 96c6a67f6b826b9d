# Default catalog: the embedded SynthHDD demo with the `sim` perception backends and the
# `mobile` model on the CPU (what `make demo` runs). Reference: docs/CATALOG.md.
store: ./cache                  # fsspec URL; ${ENV_VARS} interpolated

sources:
  demo:
    kind: synth                 # keys mirror `pipeline synth` flags
    sessions: 28                # 18 train, 3 val (what training validates on), 7 test (what the tables report)
    seed: 0
    size: [640, 360]
    fps: 10
    duration: 20                # many short sessions: scene variety is what the tiny model generalises from
    test_fraction: 0.25
    val_fraction: 0.1
  # mine: {kind: videos, path: ${VIDEOS}, labels: ${VIDEOS}/labels.parquet}
  # hdd:  {kind: hdd, root: ${HDD_ROOT}}

stages:
  frames:       {params: {fps: 3, perception_size: [640, 360], model_size: [224, 224], track_fps: 10}}   # + a 9 fps tracking series
  labels:       {params: {label_offset: 0}}
  tracks:       {backend: sim, device: cpu, params: {track_fps: 10}}   # Deep SORT at 9 fps, then stitching (README "Tracking")
  segmentation: {backend: sim}
  depth:        {backend: sim, device: cpu}
  unproject:    {params: {position: auto}}
  graphs:       {params: {top_k: 20}}
  train:        {device: cpu, params: {config: mobile, augment: placebo}}   # frozen ImageNet MobileNetV2 (README "A pretrained backbone")
  score:        {device: cpu, params: {windows: test2_dense, frame_stride: 9}}   # all three Test2 sets + every 9th window (3 s) for the frame-level metrics
  evaluate:     {params: {}}
