value:
  modes:
    regrasp:
      hidden: 64
  train:
    lr: 3.0e-4
    batch_size: 1000
