//! The ablations: named changes to the method, each the same as one configuration key
//! (`docs/learning-rule.md`, "Ablations"). They are part of the method's configuration:
//! [`Ablation::apply`] changes the keys as written, before [`LearnerConfig::validate`]
//! checks them once.
//!
//! Four change the learning rule; two change how the training episodes run (who is in the
//! loop, and whether the robot pauses at chunk boundaries), which the run's environment
//! owns: it takes those changes through [`TrainingConditions`].

use super::config::{CommittedInput, LearnerConfig};

/// A named change to the method (`smoothrl train --ablation NAME`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Ablation {
    /// The method as configured.
    #[default]
    Default,
    /// Train with synchronous execution, evaluate asynchronously
    /// (`[simulator] training_execution = "synchronous"`).
    Sync,
    /// No value term in the actor loss (`w_q = 0`).
    BcOnly,
    /// No smoothness penalty (`w_smooth = 0`).
    NoSmooth,
    /// The value gradient through the actor's whole `[0, 2n)`, the critics on its own
    /// committed frames (`committed_input = "actor-untruncated"`).
    NoTruncation,
    /// The critics without the committed frames (`committed_input = "none"`).
    NoCommitted,
    /// Nobody intervenes (`[operator] intervention = "none"`).
    NoOperator,
}

/// How the training episodes run, as far as an ablation changes it. The run's environment
/// implements it: the simulator through its `[simulator]` and `[operator]` settings.
pub trait TrainingConditions {
    /// Training episodes pause at every chunk boundary; evaluation stays asynchronous.
    fn synchronous_training(&mut self);
    /// Nobody intervenes in the training episodes.
    fn no_operator(&mut self);
}

impl Ablation {
    /// Every ablation, [`Ablation::Default`] first.
    pub const ALL: [Self; 7] = [
        Self::Default,
        Self::Sync,
        Self::BcOnly,
        Self::NoSmooth,
        Self::NoTruncation,
        Self::NoCommitted,
        Self::NoOperator,
    ];

    /// Its name on the command line and in a study's folders.
    pub fn name(self) -> &'static str {
        match self {
            Self::Default => "default",
            Self::Sync => "sync",
            Self::BcOnly => "bc-only",
            Self::NoSmooth => "no-smooth",
            Self::NoTruncation => "no-truncation",
            Self::NoCommitted => "no-committed",
            Self::NoOperator => "no-operator",
        }
    }

    /// The ablation called `name`.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|a| a.name() == name)
    }

    /// What it changes, in one line (the key it sets).
    pub fn summary(self) -> &'static str {
        match self {
            Self::Default => "the method as configured",
            Self::Sync => {
                "train with synchronous execution, evaluate asynchronously \
                 ([simulator] training_execution = \"synchronous\")"
            }
            Self::BcOnly => "no value term in the actor loss (w_q = 0)",
            Self::NoSmooth => "no smoothness penalty (w_smooth = 0)",
            Self::NoTruncation => {
                "the value gradient through the actor's whole [0, 2n), the critics on its own \
                 committed frames (committed_input = \"actor-untruncated\")"
            }
            Self::NoCommitted => {
                "the critics without the committed frames (committed_input = \"none\")"
            }
            Self::NoOperator => "nobody intervenes ([operator] intervention = \"none\")",
        }
    }

    /// Sets its key: in `config` (not yet validated) or in the training `conditions`.
    pub fn apply(self, config: &mut LearnerConfig, conditions: &mut dyn TrainingConditions) {
        match self {
            Self::Default => {}
            Self::Sync => conditions.synchronous_training(),
            Self::BcOnly => config.w_q = 0.0,
            Self::NoSmooth => config.w_smooth = 0.0,
            Self::NoTruncation => config.committed_input = CommittedInput::ActorUntruncated,
            Self::NoCommitted => config.committed_input = CommittedInput::Omitted,
            Self::NoOperator => conditions.no_operator(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Records which training conditions were changed.
    #[derive(Debug, Default, PartialEq)]
    struct Conditions {
        synchronous: bool,
        no_operator: bool,
    }

    impl TrainingConditions for Conditions {
        fn synchronous_training(&mut self) {
            self.synchronous = true;
        }

        fn no_operator(&mut self) {
            self.no_operator = true;
        }
    }

    #[test]
    fn each_ablation_is_its_name_and_changes_only_its_key() {
        let base = LearnerConfig::default();
        for ablation in Ablation::ALL {
            assert_eq!(Ablation::from_name(ablation.name()), Some(ablation));
            let (mut config, mut conditions) = (base.clone(), Conditions::default());
            ablation.apply(&mut config, &mut conditions);
            let mut expected = (base.clone(), Conditions::default());
            match ablation {
                Ablation::Default => {}
                Ablation::Sync => expected.1.synchronous = true,
                Ablation::BcOnly => expected.0.w_q = 0.0,
                Ablation::NoSmooth => expected.0.w_smooth = 0.0,
                Ablation::NoOperator => expected.1.no_operator = true,
                Ablation::NoTruncation => {
                    expected.0.committed_input = CommittedInput::ActorUntruncated
                }
                Ablation::NoCommitted => expected.0.committed_input = CommittedInput::Omitted,
            }
            assert_eq!(
                (config.clone(), conditions),
                expected,
                "{}",
                ablation.name()
            );
            let unchanged = config == base && expected.1 == Conditions::default();
            assert_eq!(
                unchanged,
                ablation == Ablation::Default,
                "{}",
                ablation.name()
            );
            // Applied before validation, every ablation of a valid configuration is valid.
            config
                .validate()
                .expect("an ablation keeps the configuration valid");
        }
        assert_eq!(Ablation::from_name("no-such"), None);
    }

    #[test]
    fn the_committed_input_values_say_what_they_do_and_read_the_earlier_spellings() {
        for (text, want) in [
            ("recorded", CommittedInput::Recorded),
            ("none", CommittedInput::Omitted),
            ("actor-untruncated", CommittedInput::ActorUntruncated),
            // The spellings of configurations written before.
            ("replay", CommittedInput::Recorded),
            ("actor", CommittedInput::ActorUntruncated),
        ] {
            let config = LearnerConfig::from_toml_str(&format!("committed_input = \"{text}\""))
                .expect("parses");
            assert_eq!(config.committed_input, want, "{text}");
        }
        let written = toml::to_string(&LearnerConfig {
            committed_input: CommittedInput::ActorUntruncated,
            ..LearnerConfig::default()
        })
        .expect("serialises");
        assert!(
            written.contains("committed_input = \"actor-untruncated\""),
            "{written}"
        );
    }
}
