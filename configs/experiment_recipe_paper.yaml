# xvo experiment recipe --grid paper: the full grid for a GPU. Every row trains with its own
# config from configs/ unchanged (the paper network at 384 x 640, SGD, 15 epochs, batch 6) on
# the synthetic domains below; the filter is the paper's tau_u.
name: paper
data_dir: ../shared/data
seeds: 3
device: auto
workers: 4
render_workers: 4
source: {preset: nuscenes, sequences: 85, frames: 200, scale: 0.4, seed: 10,
         trajectories: trajectories/nuscenes, regions: [singapore-hollandvillage]}
pool: {preset: youtube, sequences: 400, frames: 200, scale: 0.5, seed: 20}
targets:
  nuscenes: {preset: nuscenes, sequences: 40, frames: 200, scale: 0.4, seed: 30,
             trajectories: trajectories/nuscenes, exclude_regions: [singapore-hollandvillage]}
  kitti: {preset: kitti, sequences: 20, frames: 600, scale: 0.52, seed: 40,
          trajectories: trajectories/kitti, exclude: ["07"]}
  argoverse2: {preset: argoverse2, sequences: 40, frames: 159, scale: 0.31, seed: 50,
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
train: [precision=bf16]
filter: {rule: entropy}      # H < tau_u = -5.668 nats
rounds: 1                    # 2: the student_audio of round 1 labels the pool again
next_teacher: student_audio
effect_metric: t_rel
label_batch: 32
eval_batch: 32
