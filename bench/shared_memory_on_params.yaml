ros:
  network:
    shared_memory: true
