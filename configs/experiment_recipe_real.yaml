# xvo experiment recipe --grid real: self-training on REAL unlabelled dashcam video, measured on real
# KITTI 07 and its 60 % crop (never trained on). The teacher is the model the package ships (a CNN
# on DIS optical flow, trained on textured synthetic drives along real trajectories); each seed's
# students start from it and train a few hundred steps more, at a quarter of its learning rate, on
# a synthetic source of the same kind plus the pool: seven real dashcam videos (real audio where it
# is not digitally silent) and some rendered drives of other cameras, whose hidden poses check
# the pseudo-labels. Rows:
#   teacher            the shipped model as it is
#   source_only        the same extra steps on the source alone (what more training does by itself)
#   source_only_jitter the same with the translation's flow above the horizon jittered (flow_depth_jitter)
#   student_no_filter  source + every pseudo-label
#   student            source + the half of each pool video whose forward and reversed readings agree best
#   student_audio      the same + the audio task (the pool's real audio, the world's engine sound)
#   student_audio_strong  the same with the audio term weighted 500x (5.0): at the paper's 0.01 its
#                      gradient into the network is 1e-4 of the pose's, and it changes nothing
#   student_audio@r2   a second round: student_audio labels the pool again and teaches a new student
# (The flow network reads DIS flow as its input: a DIS-flow auxiliary task would ask it for its own
# input, and it has no token grid for the seg / depth decoders; those rows belong to the XVO model,
# grid quick.) With 3 seeds and --jobs 2 on a 2-core CPU, about an hour for the eight rows (measured in
# parts: 42 min for the first six, 9 min for one row more; docs/recipe-real).
# data_dir: the folder holding trajectories/{kitti,argoverse2}, real/kitti07 and real/dashcam.
name: real
data_dir: ../shared/data
seeds: 3
teacher_model: default
source:                      # labelled: the shipped model's kind of training drives (KITTI camera,
  {preset: kitti, sequences: 64, frames: 40, scale: 0.26, seed: 10, texture: [0.0, 3.0],   # textured worlds)
   trajectories: trajectories/kitti, exclude: ["07", "09", "10"]}
pool:                        # unlabelled rendered drives of other cameras (youtube: fov 50-110 deg)
  {preset: youtube, sequences: 24, frames: 24, scale: 0.15, seed: 20, texture: [0.0, 3.0]}
pool_real:                   # unlabelled real video: 2 min 21 s from seven uncalibrated cameras
  videos: [real/dashcam/erinflee__road.mp4, real/dashcam/erinflee__road_video.mp4,
           real/dashcam/kartikeybihani__dashcam.mp4, real/dashcam/kartikeybihani__dashcam1.mp4,
           real/dashcam/kartikeybihani__dashcam2.mp4, real/dashcam/solidWhiteRight.mp4,
           real/dashcam/vankata11__road.mp4]
  fps: 10
  max_side: 640              # as xvo run decodes a video
targets:                     # never trained on: KITTI 09 / 10 and Argoverse 2 drives, plain worlds
  kitti: {preset: kitti, sequences: 4, frames: 100, scale: 0.26, seed: 40,
          trajectories: trajectories/kitti, exclude: ["00", "01", "02", "03", "04", "05", "06", "07", "08"]}
  argoverse2: {preset: argoverse2, sequences: 4, frames: 100, scale: 0.1, seed: 50,
               trajectories: trajectories/argoverse2}
real:
  kitti07: {images: real/kitti07/image_0, poses: trajectories/kitti/07.txt}
  kitti07crop: {images: real/kitti07/image_0, poses: trajectories/kitti/07.txt, crop: 0.6}
rows:
  teacher: {config: teacher_nuscenes, labels: none}
  source_only: {config: student, labels: none}
  source_only_jitter:        # the same with the upper scene's depth jittered (issue "Real video": flow_depth_jitter)
    {config: student, labels: none, overrides: [flow_depth_jitter=2.0]}
  student_no_filter: {config: student_no_filter, labels: all}
  student: {config: student, labels: filter}
  student_audio: {config: student_audio, labels: filter}
  student_audio_strong:      # the paper's audio weight (0.01) leaves the term at 0.04 % of the loss here
    {config: student_audio, labels: filter, overrides: ["model_overrides=['cnn.texture=true', 'loss.lambda_a=5.0']"]}
rounds: 2
next_teacher: student_audio
next_round_rows: [student_audio]
train:                       # the shipped model's recipe (benchmarks/default_model.py) ...
  - model=flow-cnn
  - "model_overrides=['cnn.texture=true']"
  - exact_flow_prob=0.5
  - optim.name=adamw
  - optim.lr=5.0e-4           # ... at a quarter of its learning rate: a fine-tuning of the teacher
  - optim.schedule=cosine
  - optim.warmup_steps=10
  - optim.grad_clip=5.0
  - optim.weight_decay=1e-4
  - "augment={crop_prob: 0.0, flip_prob: 0.5}"
  - unc_start_step=0
  - batch_size=32
  - epochs=100000
  - max_steps=400
  - ckpt_every=100
  - log_every=20
filter: {rule: consistency-fraction, fraction: 0.5, per_sequence: true}   # each video's half whose reversal agrees best
label_batch: 16
eval_batch: 16
effect_metric: trans_err
