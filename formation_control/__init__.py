"""formation_control: leader–follower formations of unicycle robots (DIT-SMC + NDOB)."""
