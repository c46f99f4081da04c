# Preset for front ends that emit false loop closures: pass it after the defaults,
#   posegraph-node --ros-args --params-file config/posegraph.yaml --params-file config/robust.yaml
#   posegraph-replay BAG --params config/robust.yaml
# Values from `python -m posegraph_ros.bench_robust` (doc/robust.md): DCS with
# Phi = 5 plus a chi2 gate at the 0.999 quantile of chi2 with 3 degrees of freedom met the
# 30 % target on M3500, INTEL, CSAIL and a simulated Manhattan graph. Not the default: DCS also
# down-weights a true closure that must correct a large error the odometry cannot explain
# (e.g. across an odometry gap), and the gate costs one sparse factorization per closure.
/**:
  ros__parameters:
    robust_kernel: "dcs"
    robust_scale: 5.0
    loop_chi2_gate: 16.27
