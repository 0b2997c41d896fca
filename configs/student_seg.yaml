# Student + Seg (dynamic-object masks from an instance segmenter, written to mask/).
# Pool: xvo ingest VIDEOS... --fps 10 --out data/youtube
#       xvo label --model runs/teacher_nuscenes/model.safetensors --data data/youtube   (entropy < -5.668)
name: student_seg
model: paper
aux: [seg]
init: runs/teacher_nuscenes/model.safetensors
data:
  - {root: data/nuscenes-hv}
  - {root: data/youtube, pseudo: true}
optim: {name: sgd, lr: 1.0e-3, momentum: 0.9, nesterov: true, lr_decay: 0.99}
batch_size: 6
epochs: 15
