"""Object models: the pivoting screwdriver (``screwdriver``) and pose rotations (``rotations``)."""
