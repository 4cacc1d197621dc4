"""Evaluation wing: `metrics` (RE, TE, RR, IR, FMR), `datasets` (3DCSR, 3DMatch, pair lists),
`bag_dataset` (pairs from rosbag2 files; the one core module that reads ROS messages, through
`msg_adapters`), `baselines` (FPFH+RANSAC, FPFH+FGR, ICP), `evaluation` (records and reports),
`bench` (the fixed seeded suite) and `plotting`. The method itself never imports this wing."""
