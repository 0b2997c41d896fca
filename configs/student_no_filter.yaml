# Ablation 'w/o Filter': every pseudo-labelled pair is kept.
# Pool labelled with: xvo label --model runs/teacher_nuscenes/model.safetensors --data data/youtube-all --keep 1.0
name: student_no_filter
model: paper
init: runs/teacher_nuscenes/model.safetensors
data:
  - {root: data/nuscenes-hv}
  - {root: data/youtube-all, pseudo: true}
optim: {name: sgd, lr: 1.0e-3, momentum: 0.9, nesterov: true, lr_decay: 0.99}
batch_size: 6
epochs: 15
