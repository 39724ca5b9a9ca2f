value:
  modes:
    regrasp:
      hidden: 64
  train:
    lr: 1.0e-3
    batch_size: 1000
