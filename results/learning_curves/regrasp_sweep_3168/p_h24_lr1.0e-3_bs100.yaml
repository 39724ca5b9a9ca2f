value:
  modes:
    regrasp:
      hidden: 24
  train:
    lr: 1.0e-3
    batch_size: 100
