# avo protocol: the best of the 4 cells of tuning/diffusion_to_contact_high/grid.json (diffusion_to_contact, high budget, seeds 10000..10031): drop rate 0.000, median angle difference 40.87 deg.
# Base settings: the shipped configuration.
diffusion:
  contact_cost:
    weight: 1000.0
