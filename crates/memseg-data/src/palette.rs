//! Class tables: names and colours, and exact colour -> train-id lookup.

use std::collections::HashMap;

/// The label value of pixels without ground truth.
pub const IGNORE: u8 = 255;

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ClassInfo {
    pub name: String,
    pub color: [u8; 3],
}

/// A class table. Train ids are the positions in `classes`; `void` colours map to [`IGNORE`].
#[derive(Clone, Debug)]
pub struct Palette {
    pub classes: Vec<ClassInfo>,
    pub void_colors: Vec<[u8; 3]>,
    lookup: HashMap<[u8; 3], u8>,
}

impl Palette {
    pub fn new(classes: Vec<ClassInfo>, void_colors: Vec<[u8; 3]>) -> Result<Self, String> {
        if classes.len() > 255 {
            return Err(format!("{} classes: at most 255 are supported", classes.len()));
        }
        let mut lookup = HashMap::new();
        for (i, c) in classes.iter().enumerate() {
            if let Some(prev) = lookup.insert(c.color, i as u8) {
                return Err(format!(
                    "classes '{}' and '{}' share the colour {:?}",
                    classes[prev as usize].name, c.name, c.color
                ));
            }
        }
        for v in &void_colors {
            if lookup.contains_key(v) {
                return Err(format!("void colour {v:?} is also a class colour"));
            }
            lookup.insert(*v, IGNORE);
        }
        Ok(Self {
            classes,
            void_colors,
            lookup,
        })
    }

    pub fn num_classes(&self) -> usize {
        self.classes.len()
    }

    /// Train id of an exact colour, [`IGNORE`] for void, `None` for an unknown colour.
    pub fn id_of(&self, rgb: [u8; 3]) -> Option<u8> {
        self.lookup.get(&rgb).copied()
    }

    /// Colour of a train id; ignore (and anything out of range) is black.
    pub fn color_of(&self, id: u8) -> [u8; 3] {
        self.classes.get(id as usize).map(|c| c.color).unwrap_or([0, 0, 0])
    }

    pub fn index_of(&self, name: &str) -> Option<u8> {
        self.classes.iter().position(|c| c.name == name).map(|i| i as u8)
    }

    /// RUGD's 24 classes in MemSeg train-id order (RUGD id - 1), void (0,0,0) ignored.
    pub fn rugd() -> Self {
        let table: [(&str, [u8; 3]); 24] = [
            ("dirt", [108, 64, 20]),
            ("sand", [255, 229, 204]),
            ("grass", [0, 102, 0]),
            ("tree", [0, 255, 0]),
            ("pole", [0, 153, 153]),
            ("water", [0, 128, 255]),
            ("sky", [0, 0, 255]),
            ("vehicle", [255, 255, 0]),
            ("container/generic-object", [255, 0, 127]),
            ("asphalt", [64, 64, 64]),
            ("gravel", [255, 128, 0]),
            ("building", [255, 0, 0]),
            ("mulch", [153, 76, 0]),
            ("rock-bed", [102, 102, 0]),
            ("log", [102, 0, 0]),
            ("bicycle", [0, 255, 128]),
            ("person", [204, 153, 255]),
            ("fence", [102, 0, 204]),
            ("bush", [255, 153, 204]),
            ("sign", [0, 102, 102]),
            ("rock", [153, 204, 255]),
            ("bridge", [102, 255, 255]),
            ("concrete", [101, 101, 11]),
            ("picnic-table", [114, 85, 47]),
        ];
        let classes = table
            .iter()
            .map(|(n, c)| ClassInfo {
                name: n.to_string(),
                color: *c,
            })
            .collect();
        Self::new(classes, vec![[0, 0, 0]]).expect("RUGD table is consistent")
    }

    /// The colormap file RUGD ships (`RUGD_annotation-colormap.txt`): "id name R G B" lines,
    /// id 0 being void.
    pub fn to_rugd_colormap(&self) -> String {
        let mut s = String::from("0 void 0 0 0\n");
        for (i, c) in self.classes.iter().enumerate() {
            s.push_str(&format!(
                "{} {} {} {} {}\n",
                i + 1,
                c.name,
                c.color[0],
                c.color[1],
                c.color[2]
            ));
        }
        s
    }

    /// Parses a RUGD-style colormap ("id name R G B"; id 0 is void).
    pub fn from_rugd_colormap(text: &str) -> Result<Self, String> {
        let mut classes = Vec::new();
        let mut void = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() != 5 {
                return Err(format!("line {}: expected 'id name R G B', found '{line}'", n + 1));
            }
            let num = |s: &str| {
                s.parse::<u8>()
                    .map_err(|_| format!("line {}: '{s}' is not a number 0-255", n + 1))
            };
            let id: usize = f[0].parse().map_err(|_| format!("line {}: bad id '{}'", n + 1, f[0]))?;
            let color = [num(f[2])?, num(f[3])?, num(f[4])?];
            if id == 0 {
                void.push(color);
            } else {
                if id != classes.len() + 1 {
                    return Err(format!(
                        "line {}: id {id} out of order (expected {})",
                        n + 1,
                        classes.len() + 1
                    ));
                }
                classes.push(ClassInfo {
                    name: f[1].to_string(),
                    color,
                });
            }
        }
        Self::new(classes, void)
    }
}
