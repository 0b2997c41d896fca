# The paper's best student: the teacher network plus the audio decoder (docs/method.md).
base: paper
aux: [audio]
audio:
  length: 4410        # 0.1 s at 44.1 kHz: the window between two frames at 10 Hz
loss:
  lambda_a: 0.01
