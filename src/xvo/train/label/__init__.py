"""Pseudo-labelling of unlabelled video, both kinds, behind one command (``xvo label``):

- :mod:`.pose`: the teacher's pose labels, filtered by confidence (``pseudo/<seq>/labels.npz``);
- :mod:`.dense`: the auxiliary labels of pretrained models (``mask/``, ``flow/``, ``depth/``),
  with the labellers in :mod:`.labellers` (their names and OpenCV DIS flow), :mod:`.vision`
  (torchvision's Mask R-CNN and RAFT) and :mod:`.glpdepth` (GLPDepth) on the interfaces of
  :mod:`.base`, and their weights files in :mod:`.weights`.
"""

from .dense import AuxSummary, label_aux
from .pose import LabelSummary, pseudo_label, teacher_fingerprint

__all__ = ["AuxSummary", "LabelSummary", "label_aux", "pseudo_label", "teacher_fingerprint"]
