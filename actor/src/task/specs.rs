//! The tasks, each as Gymnasium 1.4.0 defines its `-v5` version (gymnasium/envs/mujoco/*_v5.py,
//! their keyword defaults, and the `max_episode_steps` of their registration). This table is the
//! one place a task is defined: names, parameters and checks elsewhere derive from it, and
//! `actor tasks` prints it for scripts.

use super::{
    BodyField, Camera, END, Health, ObsPart, Param, Position, ResetNoise, RewardTerm, TaskSpec,
};

/// Locomotion observation: qpos without the first `skip` (x, or x and y), then qvel.
const fn locomotion_obs(skip: usize, qvel_clip: Option<f64>) -> [ObsPart; 2] {
    [ObsPart::Qpos(skip..END), ObsPart::Qvel(0..END, qvel_clip)]
}

const HOPPER_OBS: [ObsPart; 2] = locomotion_obs(1, Some(10.0));
const HALF_CHEETAH_OBS: [ObsPart; 2] = locomotion_obs(1, None);
const SWIMMER_OBS: [ObsPart; 2] = locomotion_obs(2, None);
const LOCOMOTION_HEALTHY: [RewardTerm; 3] = [
    RewardTerm::Forward(Position::Qpos0),
    RewardTerm::Healthy,
    RewardTerm::CtrlCost,
];
const LOCOMOTION: [RewardTerm; 2] = [RewardTerm::Forward(Position::Qpos0), RewardTerm::CtrlCost];

/// Humanoid's and HumanoidStandup's 348 numbers: qpos[2:], qvel, cinert[1:], cvel[1:],
/// qfrc_actuator[6:] (the actuated joints), cfrc_ext[1:]; the last four each behind its switch.
const HUMANOID_OBS: [ObsPart; 6] = [
    ObsPart::Qpos(2..END),
    ObsPart::Qvel(0..END, None),
    ObsPart::Optional {
        switch: "include_cinert_in_observation",
        part: &ObsPart::Bodies {
            field: BodyField::Cinert,
            bodies: 1..END,
            clip: None,
        },
    },
    ObsPart::Optional {
        switch: "include_cvel_in_observation",
        part: &ObsPart::Bodies {
            field: BodyField::Cvel,
            bodies: 1..END,
            clip: None,
        },
    },
    ObsPart::Optional {
        switch: "include_qfrc_actuator_in_observation",
        part: &ObsPart::QfrcActuator(6..END),
    },
    ObsPart::Optional {
        switch: "include_cfrc_ext_in_observation",
        part: &ObsPart::Bodies {
            field: BodyField::CfrcExt,
            bodies: 1..END,
            clip: None,
        },
    },
];

pub static TASKS: [TaskSpec; 11] = [
    TaskSpec {
        name: "Hopper",
        model_file: "hopper.xml",
        frame_skip: 4,
        max_episode_len: 1000,
        params: &[
            Param::weight("forward_reward_weight", 1.0),
            Param::weight("ctrl_cost_weight", 1e-3),
            Param::weight("healthy_reward", 1.0),
            Param::switch("terminate_when_unhealthy", true),
            Param::range("healthy_z_range", 0.7, f64::INFINITY),
            Param::range("healthy_angle_range", -0.2, 0.2),
            Param::range("healthy_state_range", -100.0, 100.0),
            Param::scale("reset_noise_scale", 5e-3),
        ],
        observation: &HOPPER_OBS,
        rewards: &LOCOMOTION_HEALTHY,
        health: Health::Ranges,
        reset: ResetNoise::Uniform,
        camera: Camera {
            track_body: Some(2),
            distance: Some(3.0),
            lookat: Some([0.0, 0.0, 1.15]),
            elevation: Some(-20.0),
        },
    },
    TaskSpec {
        name: "HalfCheetah",
        model_file: "half_cheetah.xml",
        frame_skip: 5,
        max_episode_len: 1000,
        params: &[
            Param::weight("forward_reward_weight", 1.0),
            Param::weight("ctrl_cost_weight", 0.1),
            Param::scale("reset_noise_scale", 0.1),
        ],
        observation: &HALF_CHEETAH_OBS,
        rewards: &LOCOMOTION,
        health: Health::Always,
        reset: ResetNoise::UniformNormal,
        camera: Camera {
            distance: Some(4.0),
            ..Camera::DEFAULT
        },
    },
    TaskSpec {
        name: "Walker2d",
        model_file: "walker2d_v5.xml",
        frame_skip: 4,
        max_episode_len: 1000,
        params: &[
            Param::weight("forward_reward_weight", 1.0),
            Param::weight("ctrl_cost_weight", 1e-3),
            Param::weight("healthy_reward", 1.0),
            Param::switch("terminate_when_unhealthy", true),
            Param::range("healthy_z_range", 0.8, 2.0),
            Param::range("healthy_angle_range", -1.0, 1.0),
            Param::scale("reset_noise_scale", 5e-3),
        ],
        observation: &HOPPER_OBS,
        rewards: &LOCOMOTION_HEALTHY,
        health: Health::Ranges,
        reset: ResetNoise::Uniform,
        camera: Camera {
            track_body: Some(2),
            distance: Some(4.0),
            lookat: Some([0.0, 0.0, 1.15]),
            elevation: Some(-20.0),
        },
    },
    TaskSpec {
        name: "Swimmer",
        model_file: "swimmer.xml",
        frame_skip: 4,
        max_episode_len: 1000,
        params: &[
            Param::weight("forward_reward_weight", 1.0),
            Param::weight("ctrl_cost_weight", 1e-4),
            Param::scale("reset_noise_scale", 0.1),
        ],
        observation: &SWIMMER_OBS,
        rewards: &LOCOMOTION,
        health: Health::Always,
        reset: ResetNoise::Uniform,
        camera: Camera::DEFAULT,
    },
    TaskSpec {
        name: "Reacher",
        model_file: "reacher.xml",
        frame_skip: 2,
        max_episode_len: 50,
        params: &[
            Param::weight("reward_dist_weight", 1.0),
            Param::weight("reward_control_weight", 1.0),
        ],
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
                key: "reward_dist",
                body: "fingertip",
                minus: "target",
                weight: "reward_dist_weight",
            },
            RewardTerm::ControlPenalty,
        ],
        health: Health::Always,
        reset: ResetNoise::ReacherGoal,
        camera: Camera {
            track_body: Some(0),
            ..Camera::DEFAULT
        },
    },
    TaskSpec {
        name: "InvertedPendulum",
        model_file: "inverted_pendulum.xml",
        frame_skip: 2,
        max_episode_len: 1000,
        // Gymnasium's reward is int(not terminated): a healthy reward of 1.
        params: &[
            Param::weight("healthy_reward", 1.0),
            Param::scale("reset_noise_scale", 0.01),
        ],
        observation: &[ObsPart::Qpos(0..END), ObsPart::Qvel(0..END, None)],
        rewards: &[RewardTerm::Healthy],
        health: Health::PoleUpright,
        reset: ResetNoise::Uniform,
        camera: Camera {
            track_body: Some(0),
            distance: Some(2.04),
            ..Camera::DEFAULT
        },
    },
    TaskSpec {
        name: "InvertedDoublePendulum",
        model_file: "inverted_double_pendulum.xml",
        frame_skip: 5,
        max_episode_len: 1000,
        params: &[
            Param::weight("healthy_reward", 10.0),
            Param::scale("reset_noise_scale", 0.1),
        ],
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
        camera: Camera {
            track_body: Some(0),
            distance: Some(4.1225),
            lookat: Some([0.0, 0.0, 0.12250000000000005]),
            elevation: None,
        },
    },
    TaskSpec {
        name: "Ant",
        model_file: "ant.xml",
        frame_skip: 5,
        max_episode_len: 1000,
        params: &[
            Param::weight("forward_reward_weight", 1.0),
            Param::weight("ctrl_cost_weight", 0.5),
            Param::weight("contact_cost_weight", 5e-4),
            Param::weight("healthy_reward", 1.0),
            Param::switch("terminate_when_unhealthy", true),
            Param::range("healthy_z_range", 0.2, 1.0),
            Param::range("contact_force_range", -1.0, 1.0),
            Param::scale("reset_noise_scale", 0.1),
            Param::switch("include_cfrc_ext_in_observation", true),
        ],
        // 105 numbers: qpos[2:], qvel, and cfrc_ext[1:] clipped to contact_force_range (27
        // without the contact forces).
        observation: &[
            ObsPart::Qpos(2..END),
            ObsPart::Qvel(0..END, None),
            ObsPart::Optional {
                switch: "include_cfrc_ext_in_observation",
                part: &ObsPart::Bodies {
                    field: BodyField::CfrcExt,
                    bodies: 1..END,
                    clip: Some("contact_force_range"),
                },
            },
        ],
        rewards: &[
            // Gymnasium's main_body = 1, the torso.
            RewardTerm::Forward(Position::Body("torso")),
            RewardTerm::Healthy,
            RewardTerm::CtrlCost,
            RewardTerm::ContactCost {
                key: "reward_contact",
                weight: "contact_cost_weight",
                force_range: Some("contact_force_range"),
                cost_range: None,
            },
        ],
        health: Health::TorsoHeight {
            inclusive: true,
            finite: true,
        },
        reset: ResetNoise::UniformNormal,
        camera: Camera {
            distance: Some(4.0),
            ..Camera::DEFAULT
        },
    },
    TaskSpec {
        name: "Humanoid",
        model_file: "humanoid.xml",
        frame_skip: 5,
        max_episode_len: 1000,
        params: &[
            Param::weight("forward_reward_weight", 1.25),
            Param::weight("ctrl_cost_weight", 0.1),
            Param::weight("contact_cost_weight", 5e-7),
            Param::range("contact_cost_range", f64::NEG_INFINITY, 10.0),
            Param::weight("healthy_reward", 5.0),
            Param::switch("terminate_when_unhealthy", true),
            Param::range("healthy_z_range", 1.0, 2.0),
            Param::scale("reset_noise_scale", 1e-2),
            // HUMANOID_OBS's switches.
            Param::switch("include_cinert_in_observation", true),
            Param::switch("include_cvel_in_observation", true),
            Param::switch("include_qfrc_actuator_in_observation", true),
            Param::switch("include_cfrc_ext_in_observation", true),
        ],
        observation: &HUMANOID_OBS,
        rewards: &[
            RewardTerm::Forward(Position::MassCentre),
            RewardTerm::Healthy,
            RewardTerm::CtrlCost,
            RewardTerm::ContactCost {
                key: "reward_contact",
                weight: "contact_cost_weight",
                force_range: None,
                cost_range: Some("contact_cost_range"),
            },
        ],
        health: Health::TorsoHeight {
            inclusive: false,
            finite: false,
        },
        reset: ResetNoise::Uniform,
        camera: Camera {
            track_body: Some(1),
            distance: Some(4.0),
            lookat: Some([0.0, 0.0, 2.0]),
            elevation: Some(-20.0),
        },
    },
    TaskSpec {
        name: "HumanoidStandup",
        model_file: "humanoidstandup.xml",
        frame_skip: 5,
        max_episode_len: 1000,
        // Gymnasium 1.4.0 takes a uph_cost_weight but never applies it, so it is not offered.
        params: &[
            Param::weight("ctrl_cost_weight", 0.1),
            Param::weight("impact_cost_weight", 0.5e-6),
            Param::range("impact_cost_range", f64::NEG_INFINITY, 10.0),
            Param::scale("reset_noise_scale", 1e-2),
            // HUMANOID_OBS's switches.
            Param::switch("include_cinert_in_observation", true),
            Param::switch("include_cvel_in_observation", true),
            Param::switch("include_qfrc_actuator_in_observation", true),
            Param::switch("include_cfrc_ext_in_observation", true),
        ],
        observation: &HUMANOID_OBS,
        rewards: &[
            RewardTerm::HeightRate,
            // Gymnasium's info calls this one reward_quadctrl.
            RewardTerm::CtrlCost,
            RewardTerm::ContactCost {
                key: "reward_impact",
                weight: "impact_cost_weight",
                force_range: None,
                cost_range: Some("impact_cost_range"),
            },
            RewardTerm::Constant(1.0),
        ],
        health: Health::Always,
        reset: ResetNoise::Uniform,
        camera: Camera {
            track_body: Some(1),
            distance: Some(4.0),
            lookat: Some([0.0, 0.0, 0.8925]),
            elevation: Some(-20.0),
        },
    },
    TaskSpec {
        name: "Pusher",
        model_file: "pusher_v5.xml",
        frame_skip: 5,
        max_episode_len: 100,
        params: &[
            Param::weight("reward_near_weight", 0.5),
            Param::weight("reward_dist_weight", 1.0),
            Param::weight("reward_control_weight", 0.1),
        ],
        // 23 numbers: the arm's qpos and qvel, then the fingertip, object and goal positions.
        observation: &[
            ObsPart::Qpos(0..7),
            ObsPart::Qvel(0..7, None),
            ObsPart::BodyPos("tips_arm"),
            ObsPart::BodyPos("object"),
            ObsPart::BodyPos("goal"),
        ],
        // v5 computes these after the physics step.
        rewards: &[
            RewardTerm::Distance {
                key: "reward_dist",
                body: "object",
                minus: "goal",
                weight: "reward_dist_weight",
            },
            RewardTerm::ControlPenalty,
            RewardTerm::Distance {
                key: "reward_near",
                body: "object",
                minus: "tips_arm",
                weight: "reward_near_weight",
            },
        ],
        health: Health::Always,
        reset: ResetNoise::PusherObject,
        camera: Camera {
            distance: Some(4.0),
            ..Camera::DEFAULT
        },
    },
];
