//! The seven tasks, each as Gymnasium 1.4.0 defines its `-v5` version
//! (gymnasium/envs/mujoco/*_v5.py and the `max_episode_steps` of their registration).

use super::{END, Health, ObsPart, ResetNoise, RewardTerm, TaskParams, TaskSpec};

const NONE: TaskParams = TaskParams {
    forward_reward_weight: None,
    ctrl_cost_weight: None,
    healthy_reward: None,
    terminate_when_unhealthy: None,
    healthy_z_range: None,
    healthy_angle_range: None,
    healthy_state_range: None,
    reset_noise_scale: None,
    reward_dist_weight: None,
    reward_control_weight: None,
};

/// Locomotion observation: qpos without the first `skip` (x, or x and y), then qvel.
const fn locomotion_obs(skip: usize, qvel_clip: Option<f64>) -> [ObsPart; 2] {
    [ObsPart::Qpos(skip..END), ObsPart::Qvel(0..END, qvel_clip)]
}

const HOPPER_OBS: [ObsPart; 2] = locomotion_obs(1, Some(10.0));
const HALF_CHEETAH_OBS: [ObsPart; 2] = locomotion_obs(1, None);
const SWIMMER_OBS: [ObsPart; 2] = locomotion_obs(2, None);
const LOCOMOTION_HEALTHY: [RewardTerm; 3] = [
    RewardTerm::Forward,
    RewardTerm::Healthy,
    RewardTerm::CtrlCost,
];
const LOCOMOTION: [RewardTerm; 2] = [RewardTerm::Forward, RewardTerm::CtrlCost];

pub static TASKS: [TaskSpec; 7] = [
    TaskSpec {
        name: "Hopper",
        model_file: "hopper.xml",
        frame_skip: 4,
        max_episode_len: 1000,
        observation: &HOPPER_OBS,
        rewards: &LOCOMOTION_HEALTHY,
        health: Health::Ranges,
        reset: ResetNoise::Uniform,
        defaults: TaskParams {
            forward_reward_weight: Some(1.0),
            ctrl_cost_weight: Some(1e-3),
            healthy_reward: Some(1.0),
            terminate_when_unhealthy: Some(true),
            healthy_z_range: Some((0.7, f64::INFINITY)),
            healthy_angle_range: Some((-0.2, 0.2)),
            healthy_state_range: Some((-100.0, 100.0)),
            reset_noise_scale: Some(5e-3),
            ..NONE
        },
    },
    TaskSpec {
        name: "HalfCheetah",
        model_file: "half_cheetah.xml",
        frame_skip: 5,
        max_episode_len: 1000,
        observation: &HALF_CHEETAH_OBS,
        rewards: &LOCOMOTION,
        health: Health::Always,
        reset: ResetNoise::UniformNormal,
        defaults: TaskParams {
            forward_reward_weight: Some(1.0),
            ctrl_cost_weight: Some(0.1),
            reset_noise_scale: Some(0.1),
            ..NONE
        },
    },
    TaskSpec {
        name: "Walker2d",
        model_file: "walker2d_v5.xml",
        frame_skip: 4,
        max_episode_len: 1000,
        observation: &HOPPER_OBS,
        rewards: &LOCOMOTION_HEALTHY,
        health: Health::Ranges,
        reset: ResetNoise::Uniform,
        defaults: TaskParams {
            forward_reward_weight: Some(1.0),
            ctrl_cost_weight: Some(1e-3),
            healthy_reward: Some(1.0),
            terminate_when_unhealthy: Some(true),
            healthy_z_range: Some((0.8, 2.0)),
            healthy_angle_range: Some((-1.0, 1.0)),
            reset_noise_scale: Some(5e-3),
            ..NONE
        },
    },
    TaskSpec {
        name: "Swimmer",
        model_file: "swimmer.xml",
        frame_skip: 4,
        max_episode_len: 1000,
        observation: &SWIMMER_OBS,
        rewards: &LOCOMOTION,
        health: Health::Always,
        reset: ResetNoise::Uniform,
        defaults: TaskParams {
            forward_reward_weight: Some(1.0),
            ctrl_cost_weight: Some(1e-4),
            reset_noise_scale: Some(0.1),
            ..NONE
        },
    },
    TaskSpec {
        name: "Reacher",
        model_file: "reacher.xml",
        frame_skip: 2,
        max_episode_len: 50,
        observation: &[
            ObsPart::CosQpos(0..2),
            ObsPart::SinQpos(0..2),
            ObsPart::Qpos(2..END),
            ObsPart::Qvel(0..2, None),
            ObsPart::BodyDelta {
                body: "fingertip",
                minus: "target",
                dims: 2,
            },
        ],
        rewards: &[
            RewardTerm::Distance {
                body: "fingertip",
                minus: "target",
            },
            RewardTerm::ControlPenalty,
        ],
        health: Health::Always,
        reset: ResetNoise::ReacherGoal,
        defaults: TaskParams {
            reward_dist_weight: Some(1.0),
            reward_control_weight: Some(1.0),
            ..NONE
        },
    },
    TaskSpec {
        name: "InvertedPendulum",
        model_file: "inverted_pendulum.xml",
        frame_skip: 2,
        max_episode_len: 1000,
        observation: &[ObsPart::Qpos(0..END), ObsPart::Qvel(0..END, None)],
        // Gymnasium's reward is int(not terminated): a healthy reward of 1.
        rewards: &[RewardTerm::Healthy],
        health: Health::PoleUpright,
        reset: ResetNoise::Uniform,
        defaults: TaskParams {
            healthy_reward: Some(1.0),
            reset_noise_scale: Some(0.01),
            ..NONE
        },
    },
    TaskSpec {
        name: "InvertedDoublePendulum",
        model_file: "inverted_double_pendulum.xml",
        frame_skip: 5,
        max_episode_len: 1000,
        observation: &[
            ObsPart::Qpos(0..1),
            ObsPart::SinQpos(1..END),
            ObsPart::CosQpos(1..END),
            ObsPart::Qvel(0..END, Some(10.0)),
            ObsPart::QfrcConstraint(0..1, Some(10.0)),
        ],
        rewards: &[
            RewardTerm::Healthy,
            RewardTerm::TipDistancePenalty,
            RewardTerm::VelocityPenalty,
        ],
        health: Health::TipAbove,
        reset: ResetNoise::UniformNormal,
        defaults: TaskParams {
            healthy_reward: Some(10.0),
            reset_noise_scale: Some(0.1),
            ..NONE
        },
    },
];
