# Parameters of the ingest node, at their defaults (written from hetero_il_ros/app/settings.py).
# Use: ros2 run hetero_il_ros ingest --ros-args --params-file ingest.yaml
/**:
  ros__parameters:
    # fleet location: a folder with one bag (or sub-folder) per demonstrator, or a fleet.yaml manifest; the fleet settings (state_topic, ...) override the manifest's
    fleet: ""
    # name stamped on every chunk, to tell ingest nodes apart (empty: the node's name)
    source_id: ""
    # samples per published chunk: bounds memory per message (>= 1)
    chunk_size: 10000
    # ingest only these demonstrator ids (empty: all)
    demonstrators: [""]
