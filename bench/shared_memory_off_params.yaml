ros:
  network:
    shared_memory: false
