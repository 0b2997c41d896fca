# xvo experiment recipe --grid toy: the whole recipe at CI size (minutes on one core).
# Procedural drives only (no real data needed): the source is the nuscenes preset, many short
# drives (96 x 4 frames: 96 speeds and places; 12 x 16 frames taught the teacher to recognise
# each drive's scenery instead of its motion, and it lost to constant motion), the pool the
# youtube preset (a camera of its own per sequence, with audio), the targets held-out nuscenes drives (the teacher's own domain) and the
# kitti preset. The small XVO model at 48 x 80 from the shipped flow-pretrained encoder.
name: toy
seeds: 1
source: {preset: nuscenes, sequences: 96, frames: 4, scale: 0.06, seed: 10}
pool: {preset: youtube, sequences: 6, frames: 12, scale: 0.075, seed: 20}
targets:
  nuscenes: {preset: nuscenes, sequences: 6, frames: 30, scale: 0.06, seed: 30}
  kitti: {preset: kitti, sequences: 2, frames: 20, scale: 0.08, seed: 40}
home: nuscenes
rows:
  teacher: {config: teacher_nuscenes, labels: none}
  student_no_filter: {config: student_no_filter, labels: all}
  student: {config: student, labels: filter}
  student_audio: {config: student_audio, labels: filter}
train:                       # every row: the CPU-sized teacher recipe (configs/synthetic_teacher.yaml)
  - model=small
  - "model_overrides=['input_size=[48,80]']"
  - init_encoder=builtin
  - "freeze=[encoder.stage1]"
  - optim.name=adamw
  - optim.lr=4e-3
  - optim.schedule=cosine
  - optim.warmup_steps=20
  - optim.grad_clip=5.0
  - optim.weight_decay=1e-4
  - optim.encoder_lr_scale=0.3
  - "augment={crop_prob: 0.7, crop_min: 0.7, crop_max: 1.0, flip_prob: 0.5}"
  - unc_start_step=40
  - batch_size=16
  - epochs=100000
  - max_steps=300
  - ckpt_every=100
  - log_every=10
student_train:               # students start from the teacher: fewer steps, a gentler rate
  - max_steps=20
  - optim.lr=2e-3
  - optim.warmup_steps=5
  - unc_start_step=0
filter: {rule: consistency-fraction, fraction: 0.5}   # the pairs whose reversal agrees best (docs/training.md)
label_batch: 16
eval_batch: 16
effect_metric: ate
