# Table 1 (KITTI): the supervised teacher trained on KITTI 00, 02, 08, 09, tested on 03-07, 10.
# Paper: t_rel 3.40 %, r_rel 1.76 deg/100 m (average over the test sequences).
name: teacher_kitti
model: paper
data:
  - {root: data/kitti, seqs: ["00", "02", "08", "09"]}
val:
  - {root: data/kitti, seqs: ["03", "04", "05", "06", "07", "10"]}
optim: {name: sgd, lr: 1.0e-3, momentum: 0.9, nesterov: true, lr_decay: 0.99}
batch_size: 6
epochs: 15
