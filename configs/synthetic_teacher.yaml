# The CPU-sized teacher on the synthetic world: the recipe of `xvo demo` and benchmarks/learning.py.
# Data: xvo synth --preset kitti --sequences 64 --frames 40 --scale 0.26 --seed 0 --out data/synth-kitti
#       (procedural drives whose speed changes within and between them; --trajectory renders real paths)
name: synthetic_teacher
model: small                 # normalised GELU head, standardised pose targets
init_encoder: builtin        # the shipped flow-pretrained small encoder (xvo pretrain-encoder)
freeze: [encoder.stage1]     # keep the pretrained first flow stage; skips ~40 % of each step
data:
  - {root: data/synth-kitti, seqs: null}
augment: {crop_prob: 0.7, crop_min: 0.7, crop_max: 1.0, flip_prob: 0.5}
optim: {name: adamw, lr: 2.0e-3, schedule: cosine, warmup_steps: 30, grad_clip: 5.0, weight_decay: 1.0e-4,
        encoder_lr_scale: 0.3}
unc_start_step: 100
batch_size: 32
epochs: 100000
time_budget_s: 600           # 10 minutes of training on 2 CPU cores
workers: 2
