# The paper's teacher recipe with the released network (preset `released`, the authors' encoder
# function) started from MaskFlownet's KITTI weights, as the released code does. Get the weights
# (docs/model.md, "Released checkpoints") and convert them once:
#   xvo import maskflownet 8caNov12-1532_300000.pth --out weights/maskflownet_kitti.safetensors
# Released settings: SGD, Nesterov momentum 0.9, lr 5e-4 decayed x0.99 a epoch, batch 8.
name: teacher_kitti_released
model: released
init_encoder: weights/maskflownet_kitti.safetensors
data:
  - {root: data/kitti, seqs: ["00", "02", "08", "09"]}
val:
  - {root: data/kitti, seqs: ["03", "04", "05", "06", "07", "10"]}
optim: {name: sgd, lr: 5.0e-4, momentum: 0.9, nesterov: true, lr_decay: 0.99}
batch_size: 8
epochs: 15
