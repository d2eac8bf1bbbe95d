# Prefect deployments of the GEAR pipeline.
#
#   nohup prefect server start > prefect-server.log 2>&1 &  # (README: not --background)
#   export PREFECT_API_URL=http://127.0.0.1:4200/api
#   prefect work-pool create gear --type process     # once
#   prefect deploy --all                             # from the project folder
#   prefect worker start --pool gear                 # one or more workers
#   prefect deployment run 'gear-run/four-rooms-gear'
#
# Each autonomous run has a fixed run_id: running the deployment again (after a crash,
# a reboot, or to extend `steps`) resumes the same run from its storage and MLflow run.
name: gear-pipeline
prefect-version: 3.9.0

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $PWD }}"

definitions:
  run_defaults: &run_defaults
    entrypoint: flows/gear_flow.py:gear_run_flow
    work_pool:
      name: gear
      work_queue_name: default

deployments:
  - name: four-rooms-gear
    <<: *run_defaults
    description: GEAR on Four Rooms with oracle labels (the embedded default of `make run`).
    tags: [gear, four_rooms]
    parameters:
      env: four_rooms
      method: gear
      labeler: oracle
      steps: 30000
      seed: 0
      data_dir: ./gear-data
      run_id: four-rooms-gear-seed0

  - name: four-rooms-gear-web
    <<: *run_defaults
    description: GEAR on Four Rooms with labels from the local labelling page (gear label serve).
    tags: [gear, four_rooms, web]
    parameters:
      env: four_rooms
      method: gear
      labeler: web
      steps: 200000
      seed: 0
      data_dir: ./gear-data
      run_id: four-rooms-gear-web-seed0

  - name: locobot-gear
    <<: *run_defaults
    description: GEAR on LoCoBot navigation (MuJoCo) with oracle labels.
    tags: [gear, locobot]
    parameters:
      env: locobot
      method: gear
      labeler: oracle
      steps: 60000
      seed: 0
      data_dir: ./gear-data
      run_id: locobot-gear-seed0

  - name: pusher-gear
    <<: *run_defaults
    description: GEAR on Block Pusher (MuJoCo) with oracle labels, warm-started by 10 teleoperated demos.
    tags: [gear, pusher]
    parameters:
      env: pusher
      method: gear
      labeler: oracle
      steps: 100000
      seed: 0
      data_dir: ./gear-data
      run_id: pusher-gear-seed0
      overrides:
        demos: 10
        policy.demo_fraction: 0.25

  - name: kitchen-gear
    <<: *run_defaults
    description: GEAR on the Franka kitchen microwave (MuJoCo) with oracle labels.
    tags: [gear, kitchen]
    parameters:
      env: kitchen
      method: gear
      labeler: oracle
      steps: 100000
      seed: 0
      data_dir: ./gear-data
      run_id: kitchen-gear-seed0

  # Crowd labels beside a running run (see flows/label_flows.py). Set GEAR_MTURK_*
  # (README) and AWS credentials in the worker's environment; sandbox is the default.
  - name: four-rooms-mturk
    <<: *run_defaults
    description: GEAR on Four Rooms with labels from MTurk HITs (sandbox unless GEAR_MTURK_PRODUCTION=1).
    tags: [gear, four_rooms, mturk]
    parameters:
      env: four_rooms
      method: gear
      labeler: mturk
      steps: 200000
      seed: 0
      data_dir: s3://my-gear-bucket/gear-data
      run_id: four-rooms-gear-mturk-seed0

  - name: launch-hit-batch
    entrypoint: flows/label_flows.py:launch_label_batch
    work_pool:
      name: gear
    description: Launch one HIT batch (8 targets + 4 controls per HIT) from the run's newest shard.
    tags: [gear, mturk]
    parameters:
      run_id: four-rooms-gear-mturk-seed0
      data_dir: s3://my-gear-bucket/gear-data
      n_pairs: 96

  - name: harvest-labels
    entrypoint: flows/label_flows.py:harvest_labels_flow
    work_pool:
      name: gear
    description: Harvest submitted assignments every 5 minutes; approve/reject; log labels, annotators, cost.
    tags: [gear, mturk]
    schedules:  # paused: it needs AWS credentials (README, "Long autonomous runs", to resume it)
      - interval: 300
        active: false
    parameters:
      run_id: four-rooms-gear-mturk-seed0
      data_dir: s3://my-gear-bucket/gear-data

  # A sweep (flows/sweep.py): one run per (env, method, seed) on the flow's threads, then
  # results.md/.csv/.json and success_curves.png under <data_dir>/sweeps/<name>/ and in
  # the MLflow run of experiment gear-sweeps. Running it again trains only what is unfinished.
  - name: sweep-four-rooms
    entrypoint: flows/sweep.py:sweep_flow
    work_pool:
      name: gear
      job_variables:
        env:
          GEAR_TORCH_THREADS: "1"
    description: gear, huge and gcsl on Four Rooms, seeds 0-2, 20k env steps each, with a results table and success curves.
    tags: [gear, four_rooms, sweep]
    parameters:
      envs: [four_rooms]
      methods: [gear, huge, gcsl]
      seeds: [0, 1, 2]
      steps: 20000
      data_dir: ./gear-data
      name: four-rooms-methods
