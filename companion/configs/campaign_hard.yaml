# The harder campaign: configs/campaign.yaml with more and faster obstacles, closer misses and
# more formation encounters (python -m flowswarm_lab.campaign --config configs/campaign_hard.yaml).
# Everything not given here is campaign.yaml's, its tuned gains included: the verdict should not
# depend on the settings the laws were tuned on.
extends: campaign
name: avoidance_campaign_hard
seed: 20261222
encounters: 400
formation_fraction: 0.6
obstacles:
  count: [2, 6]
  speed_mps: [0.5, 4.0]
  miss_distance_m: [0.0, 2.0]
