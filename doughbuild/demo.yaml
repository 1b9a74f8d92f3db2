# doughbuild pipeline for recordings of the simulated rig (`doughbuild simulate DIR`),
# laid out as the thesis rig records them. `doughbuild demo DIR` copies this file into
# DIR; every path is relative to the file, so the folder can be moved.
# `doughbuild schema` prints the JSON Schema of this file.
version: 1
store: artifacts/store.zarr

shared:
  # The recording description, shared by keyframes, ingest and ingest_block (YAML anchor).
  recording: &recording
    cameras:
      - {name: cam1, kind: static}
      - {name: cam2, kind: static}
      - {name: cam3, kind: static}
      - {name: cam4, kind: static}
      - {name: cam5, kind: wrist}
      - {name: cam6, kind: wrist}
    robot:
      joint_states: /joint_states
      finger_joints: [panda_finger_joint1, panda_finger_joint2]
      base_frame: panda_link0
      hand_frame: panda_hand
      tcp_frame: panda_hand_tcp
    # pc2's clock runs 15 ms ahead of pc1 (the robot's); add this to bring it back.
    clock_offsets: {"pc2*.bag": -0.015}
  # The platform, stated once: crop, floor, calibrate and publish all read it.
  platform: &platform {center: [0.5, 0.0], size: [0.15, 0.15], top_z: 0.003, height: 0.003}
  # The fingers (the simulated rig's 18 mm cylinders), published for dynamics models.
  gripper: &gripper {finger_shape: cylinder, finger_radius: 0.009, finger_z_range: [-0.045, 0.010]}

sources:
  recordings: {glob: "recordings/{session}/{episode}/*.bag"}

sessions:
  inputs:
    calibration: "calibration/{session}/*.yaml"
    block: "calibration/{session}/block/*.bag"
    block_mesh: "calibration/{session}/block.ply"

# The geometry chain reads its inputs' arrays only (STAGE#arrays): a stage whose metrics
# change while its arrays stay (a QA setting) re-runs nothing downstream.
stages:
  keyframes:
    function: stages.keyframes:keyframes
    view: {kind: width}
    partition: episode
    inputs: {bags: source.recordings}
    params: {recording: *recording}
  ingest_block:
    function: stages.ingest:ingest_block
    partition: session
    inputs: {bags: session.block, calibration: session.calibration}
    params: {recording: *recording, max_skew: 0.17}
  calibrate:
    function: stages.calibrate:calibrate
    view: {kind: calibration}
    partition: session
    inputs: {block: ingest_block, block_mesh: session.block_mesh}
    # Register every camera to the block's known mesh; the platform square (its top plane
    # and outline) fixes the absolute frame. Real rigs without a visible platform step: anchor: mean.
    params: {method: block_mesh, anchor: platform, platform: *platform}
  ingest:
    function: stages.ingest:ingest
    view: {kind: skew}
    partition: state
    states_from: keyframes
    inputs: {bags: source.recordings, calibration: session.calibration, keyframes: keyframes}
    # The demo rig streams images at 3 Hz, so the nearest frame may be half a period
    # (0.167 s) away; the robot is still for over a second at every hover, so that is safe.
    params: {recording: *recording, max_skew: 0.17}
  merge:
    function: stages.merge:merge
    view: {kind: cameras, without: [calibrate]}
    partition: state
    states_from: keyframes
    inputs: {ingest: ingest, calibrate: calibrate}
  crop:
    function: stages.crop:crop
    view: {kind: cloud}
    partition: state
    states_from: keyframes
    inputs: {cloud: merge#arrays}
    params: {platform: *platform, z_min: 0.0, z_max: 0.1}
  hsv_mask:
    function: stages.hsv_mask:hsv_mask
    view: {kind: cloud}
    partition: state
    states_from: keyframes
    inputs: {cloud: crop#arrays}
  outliers:
    function: stages.outliers:outliers
    view: {kind: cloud}
    partition: state
    states_from: keyframes
    inputs: {cloud: hsv_mask#arrays}
  fps_shell:
    function: stages.fps:fps_shell
    view: {kind: cloud}
    partition: state
    states_from: keyframes
    inputs: {cloud: outliers#arrays}
  fps_mesh:
    # The floor and mesh work on a denser 4096-point FPS of the surface: on the simulated rig
    # it lifts completeness from ~75 % to >= 95 % and IoU from ~0.72 to 0.93-0.98 against the
    # 1024-point shell the thesis meshed (benchmarks/fidelity.py --mesh-points).
    function: stages.fps:fps_shell
    partition: state
    states_from: keyframes
    inputs: {cloud: outliers#arrays}
    params: {n_points: 4096}
  floor:
    function: stages.floor:floor
    view: {kind: cloud}
    partition: state
    states_from: keyframes
    inputs: {cloud: fps_mesh#arrays}
    params: {platform: *platform}
  mesh:
    # Poisson with the air the cameras saw through cut out (method `carved`): the scene is crop's
    # cloud, platform and table included, each point with its camera. Every accepted candidate
    # (carved, then Poisson) is kept for mesh_choice.
    function: stages.mesh:mesh
    view: {kind: mesh}
    partition: state
    states_from: keyframes
    inputs: {cloud: floor#arrays, scene: crop#arrays}
  volume_prior:
    # Play-Doh keeps its volume through a squeeze: per state, the median of the episode's other
    # states' mesh volumes (reads mesh's metrics only).
    function: stages.mesh:volume_prior
    partition: episode
    inputs: {mesh: mesh#attrs}
  mesh_choice:
    # The state's mesh: the first candidate within 3 % of its prior, else the nearest (qa flags it).
    function: stages.mesh:choose
    view: {kind: mesh}
    partition: state
    states_from: keyframes
    inputs: {mesh: mesh, prior: volume_prior#arrays}
  inside_sample:
    function: stages.inside_sample:inside_sample
    view: {kind: cloud}
    partition: state
    states_from: keyframes
    inputs: {mesh: mesh_choice#arrays}
  refine:
    function: stages.refine:refine
    view: {kind: cloud}
    partition: state
    states_from: keyframes
    inputs: {cloud: inside_sample#arrays, floor: floor#arrays}
  fps_volume:
    function: stages.fps:fps_volume
    view: {kind: cloud, thumbnail: true}
    partition: state
    states_from: keyframes
    inputs: {cloud: refine#arrays}
  qa:
    # Quality flags per episode; reads only the metrics of its inputs (#attrs).
    function: stages.qa:qa
    partition: episode
    inputs: {mesh: mesh_choice#attrs, ingest: ingest#attrs, retention: outliers#attrs, calibrate: calibrate#attrs}
  publish:
    function: stages.publish:publish
    partition: dataset
    inputs: {keyframes: keyframes, shell: fps_shell#arrays, volumetric: fps_volume#arrays, dense: refine#arrays, qa: qa#attrs}
    params: {platform: *platform, gripper: *gripper}

overrides: []
