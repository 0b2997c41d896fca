# The teacher of the cross-dataset tables: nuScenes, region singapore-hollandvillage (85 scenes).
# Data: xvo convert nuscenes --dataroot NUSCENES --regions singapore-hollandvillage --out data/nuscenes-hv
# Paper (KITTI 00-10, no fine-tuning): t_rel 26.16 %, r_rel 6.84 deg/100 m, se 0.25.
name: teacher_nuscenes
model: paper
data:
  - {root: data/nuscenes-hv}
optim: {name: sgd, lr: 1.0e-3, momentum: 0.9, nesterov: true, lr_decay: 0.99}
batch_size: 6
epochs: 15
