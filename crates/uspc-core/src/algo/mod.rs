//! The learner families: [`td3lag`] (TD3 / TD3-Lag and their UCB / USPC variants) and
//! [`cvpo`] (CVPO and its UCB / USPC variants).

pub mod cvpo;
pub mod td3lag;
