//! The three keyframes of a demonstration step.

use std::fmt;

/// Pick, preplace or place: which keyframe a sample, a prediction or a
/// view belongs to. Stored as its name ("pick", "preplace", "place").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Phase {
    Pick,
    Preplace,
    Place,
}

impl Phase {
    /// In the order of a step.
    pub const ALL: [Phase; 3] = [Phase::Pick, Phase::Preplace, Phase::Place];

    pub fn name(self) -> &'static str {
        match self {
            Phase::Pick => "pick",
            Phase::Preplace => "preplace",
            Phase::Place => "place",
        }
    }

    /// The phase of a stored or annotated name (case and spaces aside).
    pub fn parse(name: &str) -> Option<Phase> {
        match name.trim().to_ascii_lowercase().as_str() {
            "pick" => Some(Phase::Pick),
            "preplace" => Some(Phase::Preplace),
            "place" => Some(Phase::Place),
            _ => None,
        }
    }
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_typos_do_not_become_place() {
        for p in Phase::ALL {
            assert_eq!(Phase::parse(p.name()), Some(p));
        }
        assert_eq!(Phase::parse(" Pick "), Some(Phase::Pick));
        assert_eq!(Phase::parse("plcae"), None);
    }
}
