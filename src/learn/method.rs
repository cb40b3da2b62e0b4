//! The lifelong methods as a closed enum: what `run.json`, `results.json` and the
//! command line call them, and which sub-modules' base weights each trains. It sits
//! below the trainer, the lifelong loop and the run files, which all name it.

use serde::{Deserialize, Serialize};

use super::policy::{FUSION, HEAD, STATE, TEMPORAL, TEXT, VISION};
use super::tail;

/// The lifelong methods. A closed enum: a new method is a compile error wherever it must be handled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    Dmpel,
    SeqftFull,
    SeqftFrozen,
    SeqftLora,
    Er,
    Ewc,
    Tail,
    TailPaper,
    Iscil,
    L2m,
    Packnet,
    Multitask,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Dmpel => "dmpel",
            Method::SeqftFull => "seqft-full",
            Method::SeqftFrozen => "seqft-frozen",
            Method::SeqftLora => "seqft-lora",
            Method::Er => "er",
            Method::Ewc => "ewc",
            Method::Tail => "tail",
            Method::TailPaper => "tail-paper",
            Method::Iscil => "iscil",
            Method::L2m => "l2m",
            Method::Packnet => "packnet",
            Method::Multitask => "multitask",
        }
    }

    /// Sub-modules whose base weights train (indices into [`super::policy::SUBMODULES`]).
    pub fn base_groups(self) -> &'static [usize] {
        match self {
            Method::SeqftFull | Method::Er | Method::Ewc | Method::Packnet | Method::Multitask => {
                &[VISION, TEXT, STATE, FUSION, TEMPORAL, HEAD]
            }
            Method::SeqftFrozen => &[STATE, FUSION, TEMPORAL, HEAD],
            Method::TailPaper => &tail::COPIED,
            Method::Dmpel | Method::SeqftLora | Method::Tail | Method::Iscil | Method::L2m => &[],
        }
    }

    /// Whether the method trains LoRA experts (its results record their counts).
    pub fn uses_experts(self) -> bool {
        matches!(
            self,
            Method::Dmpel | Method::SeqftLora | Method::Tail | Method::TailPaper | Method::Iscil | Method::L2m
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::ValueEnum;

    #[test]
    fn names_are_the_serde_and_command_line_spellings() {
        for m in Method::value_variants() {
            assert_eq!(serde_json::to_string(m).unwrap(), format!("\"{}\"", m.name()));
            assert_eq!(m.to_possible_value().unwrap().get_name(), m.name());
        }
    }
}
