# KITTI-360 (https://www.cvlibs.net/datasets/kitti-360/): several real
# sequences for `fpgs-flow batch-stylize`, which runs every sequence x every
# style and caches each (sequence, style) task on its own.
#
# 1. Download into one root (the layout the kitti360 reader reads):
#      calibration/perspective.txt, calibration/calib_cam_to_pose.txt
#      data_poses/<sequence>/poses.txt (or cam0_to_world.txt)
#      data_2d_raw/<sequence>/image_00/data_rect/*.png (and image_01)
#      data_2d_semantics/train/<sequence>/image_00/semantic/*.png  (optional: label maps -> encoder labels)
#      data_3d_semantics/train/<sequence>/static/*.ply              (optional: initial points)
#      data_3d_bboxes/train_full/<sequence>.xml (or train/)         (optional: moving objects, 4D)
# 2. Set root below (relative to this file, or absolute), then write a
#    pipeline for it:
#      fpgs-flow init --kitti360 datasets/KITTI-360 --sequence 2013_05_28_drive_0000_sync \
#          --sequence 2013_05_28_drive_0003_sync --styles my_styles/ --out kitti.yaml
#    or point pipeline_drive.yaml's `dataset:` at this file.
# 3. fpgs-flow batch-stylize kitti.yaml [--styles other_styles/]
#
# Only the perspective cameras 00/01 are read (02/03 are fisheye). Each
# sequence is one `sequence` partition: ingest, reconstruction, semantic
# field and stylisation run per sequence.
name: kitti360
reader: kitti360
root: ../datasets/KITTI-360
sequences:
  - 2013_05_28_drive_0000_sync      # suburban streets, the sequence most papers show
  - 2013_05_28_drive_0003_sync      # short, a good first test
  - 2013_05_28_drive_0007_sync      # long straight road
  - 2013_05_28_drive_0010_sync
# START:END (frame indices, inclusive) applied to every sequence above: a
# window of ~100 frames keeps a 4D reconstruction within a few GB. A
# sequence that needs another window goes into a manifest of its own.
frames: "250:349"
cameras: ["00", "01"]
test_every: 8                       # every 8th frame is a test view (0: none)
