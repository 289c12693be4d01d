rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    vbi_twin.generator: vbi-twin bag synth
    vbi_twin.settings: '{"band_hz": null, "delay_s": 1.0, "include_vehicle": true,
      "noise_std": 0.001, "rate_hz": 128.0, "scenario": "lab_beam", "seed": 1, "source":
      "config/lab_beam.yaml", "speed": null, "storage": "mcap"}'
    vbi_twin.synthetic: 'true'
  duration:
    nanoseconds: 5476562500
  files:
  - duration:
      nanoseconds: 5476562500
    message_count: 2809
    path: lab_beam_synthetic_128hz.mcap
    starting_time:
      nanoseconds_since_epoch: 0
  message_count: 2809
  relative_file_paths:
  - lab_beam_synthetic_128hz.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 0
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1
    topic_metadata:
      name: /synthetic
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/String
      type_description_hash: 
        RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18
  - message_count: 702
    topic_metadata:
      name: /bridge/imu/midspan
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Imu
      type_description_hash: 
        RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b
  - message_count: 702
    topic_metadata:
      name: /bridge/imu/quarter_span
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Imu
      type_description_hash: 
        RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b
  - message_count: 702
    topic_metadata:
      name: /vehicle/imu
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/Imu
      type_description_hash: 
        RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b
  - message_count: 702
    topic_metadata:
      name: /vehicle/position
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/PointStamped
      type_description_hash: 
        RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897
  version: 9
