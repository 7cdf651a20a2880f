# Stand-in of FastWAM's configs/data/libero_2cam.yaml (tests only), the keys the LIBERO eval reads.
train:
  shape_meta:
    images:
      - key: image
        raw_shape: [3, 512, 512]
        shape: [3, 224, 224]
      - key: wrist_image
        raw_shape: [3, 512, 512]
        shape: [3, 224, 224]
  num_frames: 33
  action_video_freq_ratio: 4 # 32 action, 9 video frames
  video_size: [224, 448]
  concat_multi_camera: "horizontal"
  processor:
    num_output_cameras: 2
    action_output_dim: 7
    proprio_output_dim: 8
