# `small_c256` on 4096 input points instead of 2048 (same weights: PointNet++ takes any cloud
# size). Issue 12, twenty-eighth session: the containers model's held-out orientation term has
# stayed at 0.079 for three rounds, and on the corrugated walls (12-35 cm period) the 2048 input
# points lie about 4 cm apart; twice the points put a first-level centroid's 16 neighbours
# within about 1/sqrt(2) of the radius, to see whether the spray directions become learnable.
base: small_c256.yaml
model:
  num_points: 4096
