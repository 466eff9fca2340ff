//! The datasets memseg reads, by the names that configs (`data.dataset`) and the CLI give them.

use serde::{Deserialize, Serialize};

/// One kind of dataset: where its samples come from and how its labels are encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DatasetKind {
    /// The synthetic off-road scenes, generated under the root when missing.
    Synthetic,
    /// The RUGD distribution unpacked under the root, split by sequence.
    Rugd,
    /// A RUGD-layout tree with "image label" list files.
    RugdList,
    /// RELLIS-3D under the root, split by its `.lst` files.
    Rellis,
    /// `images/` and `masks/` under the root, with a class file.
    Folder,
}

impl DatasetKind {
    pub const ALL: [DatasetKind; 5] = [Self::Synthetic, Self::Rugd, Self::RugdList, Self::Rellis, Self::Folder];

    /// The name a config or the CLI gives.
    pub fn name(self) -> &'static str {
        match self {
            Self::Synthetic => "synthetic",
            Self::Rugd => "rugd",
            Self::RugdList => "rugd-list",
            Self::Rellis => "rellis",
            Self::Folder => "folder",
        }
    }

    /// Labels stored as class ids (mapped through a table) rather than as palette colours.
    pub fn id_labels(self) -> bool {
        matches!(self, Self::Rellis | Self::Folder)
    }

    /// "'a', 'b', ... or 'z'": the valid names, for error messages.
    pub fn expected(kinds: &[DatasetKind]) -> String {
        let names: Vec<String> = kinds.iter().map(|k| format!("'{}'", k.name())).collect();
        match names.split_last() {
            Some((last, [])) => last.clone(),
            Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
            None => String::new(),
        }
    }
}

impl std::fmt::Display for DatasetKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for DatasetKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| format!("dataset '{s}': expected {}", Self::expected(&Self::ALL)))
    }
}

impl TryFrom<String> for DatasetKind {
    type Error = String;

    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<DatasetKind> for String {
    fn from(k: DatasetKind) -> String {
        k.name().to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_a_wrong_one_lists_the_valid_ones() {
        for k in DatasetKind::ALL {
            assert_eq!(k.name().parse::<DatasetKind>(), Ok(k));
            assert_eq!(String::from(k), k.to_string());
        }
        let e = "coco".parse::<DatasetKind>().unwrap_err();
        assert_eq!(
            e,
            "dataset 'coco': expected 'synthetic', 'rugd', 'rugd-list', 'rellis' or 'folder'"
        );
    }
}
