# Parameters of `ros2 run dreamx_phi_ros predictor --ros-args --params-file config/predictor.yaml`.
# `/**` matches the node whatever it is named or remapped to. Every parameter is read-only (read
# once at start); docs/node.md describes each, `ros2 param describe` shows descriptors and ranges.
# A float parameter also takes an integer (plan_period: 1 is 1.0).
/**:
  ros__parameters:
    checkpoint: ""             # model folder (config.json + *.safetensors); "" = the shipped model
    device: cpu                # torch device: cpu, cuda, cuda:1, ...
    dtype: float32             # float32 | bfloat16 | float16
    threads: 1                 # PyTorch CPU threads; 0 = one per core (idle CPU only)
    switch_interval_ms: 0.25   # Python's thread switch interval (process-wide); 0 = the interpreter's
    decoder: full              # full (the VAE's) | tiny (the checkpoint's tiny_decoder/, faster)
    steps: 0                   # sampler steps; 0 = the model's default (the distilled student's 4)
    seed: 0                    # noise seed: the same plan and frame give the same rollout
    warmup: true               # one rollout at start, before subscribing
    arms: [left, right]        # one arm for a single-arm robot; the other is identity, g = 0
    plan_period: 0.0           # s between planned poses = between predicted frames; 0 = the model's
    max_horizon: 0             # longest plan in poses; 0 = the model's max_frames; longer: chained
    plan_frame: world          # required header.frame_id of plan/<arm>; "" accepts any one
    plan_timeout: 0.5          # s a partial plan waits for its other parts
    max_plan_age: 2.0          # s a complete plan may wait for the model before it is stale
    max_batch: 8               # plans per predict_many call
    plan_queue_depth: 32       # complete plans waiting; beyond, the oldest is dropped
    image_transport: raw       # raw (observation/image) | compressed (observation/image/compressed)
    observation_memory: 60     # images kept by stamp (2 s at 30 Hz); a plan starts from the last one at or before its stamp
    default_instruction: ""    # used until a message arrives on instruction
    image_qos: sensor_data     # sensor_data | reliable | best_effort
    image_qos_depth: 1
    plan_qos: reliable
    plan_qos_depth: 32         # >= the number of candidate plans sent at once
    output_qos: reliable       # prediction/image and /filmstrip; prediction/rollout is always reliable
    output_qos_depth: 64       # per-frame subscribers need depth >= horizon x plans in a batch
    publish_frames: true       # prediction/image: one Image per frame
    publish_filmstrip: true    # prediction/filmstrip: one Image per rollout (T frames stacked)
    goal_topic: ""             # e.g. goal/image (volatile or latched publisher): notices carry goal_distance
    diagnostics_period: 1.0    # s between /diagnostics messages
    warn_period: 5.0           # s between two warnings of one kind
