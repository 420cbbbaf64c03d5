//! The learner families: [`cvpo`] (CVPO and its UCB / USPC variants).

pub mod cvpo;
