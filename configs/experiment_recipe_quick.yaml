# xvo experiment recipe --grid quick: the recipe on a 2-core CPU (50 minutes measured for the rows
# teacher, student_no_filter, student, student_audio with 3 seeds and --jobs 2).
# data_dir: the folder holding trajectories/{nuscenes,kitti,argoverse2} (KITTI-format files;
# nuscenes/regions.json maps a region to its file stems) and real/kitti07 (frames + ground truth).
name: quick
data_dir: ../shared/data
seeds: 3
source:                      # labelled: nuScenes camera along the paths of the paper's training region
  {preset: nuscenes, sequences: 96, frames: 24, scale: 0.12, seed: 10,
   trajectories: trajectories/nuscenes, regions: [singapore-hollandvillage]}
pool:                        # unlabelled: youtube cameras (fov 50-110 deg, height, pitch), with audio
  {preset: youtube, sequences: 48, frames: 24, scale: 0.15, seed: 20}
targets:                     # never trained on
  nuscenes: {preset: nuscenes, sequences: 6, frames: 120, scale: 0.12, seed: 30,
             trajectories: trajectories/nuscenes, exclude_regions: [singapore-hollandvillage]}
  kitti: {preset: kitti, sequences: 6, frames: 120, scale: 0.16, seed: 40,
          trajectories: trajectories/kitti, exclude: ["07"]}
  argoverse2: {preset: argoverse2, sequences: 6, frames: 120, scale: 0.1, seed: 50,
               trajectories: trajectories/argoverse2}
home: nuscenes
real:
  kitti07: {images: real/kitti07/image_0, poses: trajectories/kitti/07.txt}
rows:
  teacher: {config: teacher_nuscenes, labels: none}
  student_no_filter: {config: student_no_filter, labels: all}
  student: {config: student, labels: filter}
  student_audio: {config: student_audio, labels: filter}
  student_seg: {config: student_seg, labels: filter}
  student_flow: {config: student_flow, labels: filter}
  student_depth: {config: student_depth, labels: filter}
  student_all: {config: student_all, labels: filter}
train:                       # every row: the CPU-sized teacher recipe (configs/synthetic_teacher.yaml)
  - model=small
  - init_encoder=builtin
  - "freeze=[encoder.stage1]"
  - optim.name=adamw
  - optim.lr=2e-3
  - optim.schedule=cosine
  - optim.warmup_steps=30
  - optim.grad_clip=5.0
  - optim.weight_decay=1e-4
  - optim.encoder_lr_scale=0.3
  - "augment={crop_prob: 0.7, crop_min: 0.7, crop_max: 1.0, flip_prob: 0.5}"
  - unc_start_step=100
  - batch_size=32
  - epochs=100000
  - max_steps=300
  - ckpt_every=100
  - log_every=20
student_train:
  - max_steps=100
  - optim.warmup_steps=10
  - unc_start_step=0
filter: {rule: fraction, fraction: 0.5}   # the teacher's entropies are not calibrated to tau_u on this budget
effect_metric: ate
