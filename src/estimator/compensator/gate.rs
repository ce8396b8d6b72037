//! The innovation gate the models share. Once a model has learned from
//! `after` samples, a sample whose innovation fails the model's test is
//! refused and counted; `reopen_after` refusals in a row say the world has
//! changed (new iron, a compass moved), not the samples, and the next one
//! is let through so the model relearns. Each model keeps its own test (a
//! χ² of the field residual, k σ of the heading innovation) and its own
//! config keys; the rule around the test is this one.

use serde::{Deserialize, Serialize};

/// The gate's settings, from a model's config section.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GateRule {
    /// Samples learned from before the test applies.
    pub after: u64,
    /// Refusals in a row after which the next sample passes.
    pub reopen_after: u32,
}

/// What the gate says about the sample at hand, before its test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Check {
    /// The model's test applies to it.
    pub tested: bool,
    /// It comes after `reopen_after` refusals: it passes, and the model
    /// should take its innovation as the new noise level.
    pub reopening: bool,
}

/// The gate's state: the refusals in a row (saved with the model, as the
/// number it is).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Gate {
    refused_in_a_row: u32,
}

impl Gate {
    /// A gate after `refused_in_a_row` refusals (a restored state).
    pub fn with_refusals(refused_in_a_row: u32) -> Self {
        Gate { refused_in_a_row }
    }

    pub fn refusals_in_a_row(&self) -> u32 {
        self.refused_in_a_row
    }

    /// Whether the test applies to a sample, with `learned` samples behind
    /// the model (or behind the part of it the sample trains).
    pub fn check(&self, rule: GateRule, learned: u64) -> Check {
        let reopening = self.refused_in_a_row >= rule.reopen_after;
        Check {
            tested: learned >= rule.after && !reopening,
            reopening,
        }
    }

    /// The sample failed the test: one more refusal in a row.
    pub fn refused(&mut self) {
        self.refused_in_a_row = self.refused_in_a_row.saturating_add(1);
    }

    /// The model learned from the sample: the run of refusals is over.
    pub fn learned(&mut self) {
        self.refused_in_a_row = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const RULE: GateRule = GateRule {
        after: 10,
        reopen_after: 3,
    };

    #[test]
    fn given_a_new_model_then_nothing_is_tested() {
        let g = Gate::default();
        assert!(!g.check(RULE, 9).tested);
        assert!(g.check(RULE, 10).tested);
    }

    #[test]
    fn given_refusals_in_a_row_when_they_reach_the_limit_then_the_next_passes_and_says_so() {
        let mut g = Gate::default();
        for _ in 0..2 {
            g.refused();
            assert_eq!(
                g.check(RULE, 100),
                Check {
                    tested: true,
                    reopening: false
                }
            );
        }
        g.refused();
        assert_eq!(
            g.check(RULE, 100),
            Check {
                tested: false,
                reopening: true
            }
        );
        g.learned();
        assert_eq!(g.refusals_in_a_row(), 0);
        assert!(g.check(RULE, 100).tested);
    }

    #[test]
    fn it_is_saved_as_the_bare_count() {
        let g = Gate::with_refusals(7);
        assert_eq!(serde_json::to_string(&g).unwrap(), "7");
        assert_eq!(serde_json::from_str::<Gate>("7").unwrap(), g);
    }
}
