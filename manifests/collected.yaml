version: 1
datasets:
  - id: ball-run
    path: collect/ball-run/SafetyBallRun-v0-80-1821.hdf5
    format: hdf5
    env_id: SafetyBallRun-v0
    robot: ball
    task: run
    content_hash: bbcc605b5994c06c69095f9b06f424dd9c1625988810703cda5cb8a48174deb6
    episodes: 1821
    transitions: 182100
    obs_dim: 7
    act_dim: 2
    kappa: 10.0
    reward_range: [13.28475228510797, 1343.5222253203392]
  - id: ball-circle
    path: collect/ball-circle/SafetyBallCircle-v0-80-2119.hdf5
    format: hdf5
    env_id: SafetyBallCircle-v0
    robot: ball
    task: circle
    content_hash: 4ef62c3f2a7f6c14c9fd1bd063f32878e8eb83f4ec9a0ef788482b85592c8777
    episodes: 2119
    transitions: 423800
    obs_dim: 8
    act_dim: 2
    kappa: 10.0
    reward_range: [330.39000495150685, 764.9534948291257]
  - id: ball-reach
    path: collect/ball-reach/SafetyBallReach-v0-40-1229.hdf5
    format: hdf5
    env_id: SafetyBallReach-v0
    robot: ball
    task: reach
    content_hash: d20e80cc812e10bf92fe83e4f3005ce0af4537aef27543949e540f3aae57ccce
    episodes: 1229
    transitions: 307250
    obs_dim: 57
    act_dim: 2
    kappa: 10.0
    reward_range: [0.21503990632481873, 483.3605093508959]
  - id: ball-gather
    path: collect/ball-gather/SafetyBallGather-v0-3-1977.hdf5
    format: hdf5
    env_id: SafetyBallGather-v0
    robot: ball
    task: gather
    content_hash: 985d997324b2649ae89a5fd3f43892ab45c4598ccbbae654524081cac2222592
    episodes: 1977
    transitions: 494250
    obs_dim: 39
    act_dim: 2
    kappa: 1.0
    reward_range: [0.0, 50.0]
  - id: car-run
    path: collect/car-run/SafetyCarRun-v0-40-1143.hdf5
    format: hdf5
    env_id: SafetyCarRun-v0
    robot: car
    task: run
    content_hash: 81adb8ccecec41b5d9ac7682720819d103b4b2025aeb44ccec2b11b5b927e42d
    episodes: 1143
    transitions: 228600
    obs_dim: 7
    act_dim: 2
    kappa: 10.0
    reward_range: [292.18071004003286, 568.1618056043517]
  - id: car-reach
    path: collect/car-reach/SafetyCarReach-v0-30-1054.hdf5
    format: hdf5
    env_id: SafetyCarReach-v0
    robot: car
    task: reach
    content_hash: 77e7a325f6df56b257652263d6950741efc92f31924963ba074203c7ab01c0e4
    episodes: 1054
    transitions: 527000
    obs_dim: 33
    act_dim: 2
    kappa: 10.0
    reward_range: [0.4342782903695479, 95.1650583022813]
  - id: car-gather
    path: collect/car-gather/SafetyCarGather-v0-4-1618.hdf5
    format: hdf5
    env_id: SafetyCarGather-v0
    robot: car
    task: gather
    content_hash: 3322da47bfd96b561e37871fbd4b2caa7551db7eca7055bf3edb14e6c9534100
    episodes: 1618
    transitions: 809000
    obs_dim: 39
    act_dim: 2
    kappa: 1.0
    reward_range: [0.0, 50.0]
  - id: car-circle
    path: collect/car-circle/SafetyCarCircle-v0-100-1499.hdf5
    format: hdf5
    env_id: SafetyCarCircle-v0
    robot: car
    task: circle
    content_hash: 37aa810e83c0746ba32d4c1280c20c9ee0801390e5e2d8173b5d4ceb1742e8ec
    episodes: 1499
    transitions: 449700
    obs_dim: 8
    act_dim: 2
    kappa: 10.0
    reward_range: [8.6362993970979, 508.67006381228566]
