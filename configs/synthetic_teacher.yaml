# A CPU-sized teacher on the synthetic world (xvo synth), the project's own learning benchmark.
# Data: xvo synth --preset kitti --sequences 8 --frames 200 --scale 0.25 --seed 0 --out data/synth-kitti
name: synthetic_teacher
model: small
data:
  - {root: data/synth-kitti, seqs: ["00", "01", "02", "03", "04", "05"]}
val:
  - {root: data/synth-kitti, seqs: ["06", "07"]}
augment: {crop_prob: 0.7, crop_min: 0.7, crop_max: 1.0, flip_prob: 0.5}
optim: {name: adamw, lr: 3.0e-4, lr_decay: 0.95}
batch_size: 8
epochs: 20
workers: 2
