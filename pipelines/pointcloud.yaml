# doughbuild pipeline for clouds merged elsewhere: RoboCook's captures (4 RealSense D415,
# beige dough on a grey table), one `<state>_raw.ply` per dough state, already cropped and
# in the robot base frame. They enter at `crop`: no bags, no calibration, no key frames.
# Paths are relative to this file. Build: doughbuild build -p pipelines/pointcloud.yaml
version: 1
store: artifacts/store.zarr

shared:
  # RoboCook's platform: their cloud is cropped to x 0.35-0.50, y -0.15-0; the dough lies on
  # the table itself, whose top is at about 3 mm (table points 2-3 mm). There is no raised
  # step: `height` only places the published centre (table_z = top_z - height = 2 mm) and
  # would feed calibrate, which this rig does not run.
  platform: &platform {center: [0.425, -0.075], size: [0.15, 0.15], top_z: 0.003, height: 0.001}

sources:
  # ../shared/real/dough/robocook/<episode>/<state>_raw.ply; each file is one state.
  captures: {glob: "../../shared/real/dough/robocook/{episode}/{state}_raw.ply"}

# The geometry chain reads its inputs' arrays only (STAGE#arrays), as pipeline.yaml does: a
# metrics-only change (fps_mesh's flag, a QA setting) re-runs nothing downstream.
stages:
  pointcloud:
    function: stages.pointcloud:pointcloud
    view: {kind: cloud}
    partition: state
    states_from: source.captures
    inputs: {files: source.captures}
    params: {filename: "{state}_raw.ply"}
  states:
    # The episode's states in the layout publish reads from keyframes; no actions (a capture
    # folder holds no robot trace), so data/has_action is false throughout.
    function: stages.pointcloud:pointcloud_states
    partition: episode
    inputs: {clouds: pointcloud#attrs}
  crop:
    function: stages.crop:crop
    view: {kind: cloud}
    partition: state
    states_from: source.captures
    inputs: {cloud: pointcloud#arrays}
    params: {platform: *platform, z_min: 0.0, z_max: 0.1}
  hsv_mask:
    # RoboCook's dough is beige to pink (hue 172-40, wrapping through red); the table is
    # violet-grey (hue 150-170). S >= 20 drops greys whose hue is noise, V >= 60 deep shadow.
    function: stages.hsv_mask:hsv_mask
    view: {kind: cloud}
    partition: state
    states_from: source.captures
    inputs: {cloud: crop#arrays}
    params: {low: [172, 20, 60], high: [40, 255, 255]}
  outliers:
    function: stages.outliers:outliers
    view: {kind: cloud}
    partition: state
    states_from: source.captures
    inputs: {cloud: hsv_mask#arrays}
  fps_shell:
    # 1024 points, as published; RoboCook's captures keep 1,151-1,971 dough points.
    function: stages.fps:fps_shell
    view: {kind: cloud}
    partition: state
    states_from: source.captures
    inputs: {cloud: outliers#arrays}
  fps_mesh:
    # The floor and mesh's denser cloud: 4096 points on the simulated rig's six cameras, more
    # than a RoboCook capture holds; `too_few: all` meshes every dough point instead (and
    # flags it, kind fps). Its size is free: only floor and mesh read it, publish does not.
    function: stages.fps:fps_shell
    partition: state
    states_from: source.captures
    inputs: {cloud: outliers#arrays}
    params: {n_points: 4096, too_few: all}
  floor:
    function: stages.floor:floor
    view: {kind: cloud}
    partition: state
    states_from: source.captures
    inputs: {cloud: fps_mesh#arrays}
    params: {platform: *platform}
  mesh:
    function: stages.mesh:mesh
    view: {kind: mesh}
    partition: state
    states_from: source.captures
    inputs: {cloud: floor#arrays}
  inside_sample:
    function: stages.inside_sample:inside_sample
    view: {kind: cloud}
    partition: state
    states_from: source.captures
    inputs: {mesh: mesh#arrays}
  refine:
    function: stages.refine:refine
    view: {kind: cloud}
    partition: state
    states_from: source.captures
    inputs: {cloud: inside_sample#arrays, floor: floor#arrays}
  fps_volume:
    function: stages.fps:fps_volume
    view: {kind: cloud, thumbnail: true}
    partition: state
    states_from: source.captures
    inputs: {cloud: refine#arrays}
  qa:
    # Volume, mesh and retention flags; no calibrate or ingest here, so no calibration or
    # skew checks (attrs `checks` lists those that ran).
    function: stages.qa:qa
    partition: episode
    inputs: {mesh: mesh#attrs, retention: outliers#attrs}
  publish:
    # The gripper attribute keeps its default: the captures carry no actions to pair it with.
    function: stages.publish:publish
    partition: dataset
    inputs: {keyframes: states, shell: fps_shell#arrays, volumetric: fps_volume#arrays, dense: refine#arrays, qa: qa#attrs}
    params: {platform: *platform}

overrides: []
