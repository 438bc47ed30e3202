# The campaign on quadcopters: configs/campaign.yaml's encounters flown by the scenario's Table 2
# quadcopter under the emulated PX4-style flight stack (1 kHz), through the companion's setpoint
# mode of the scenario (position_velocity by default), batched like the point masses.
extends: campaign
name: avoidance_campaign_quadcopter
model: quadcopter
encounters: 200
