//! RIHS01 type hashes (REP-2011), computed the way `rosidl_generator_type_description` does:
//! SHA-256 over a JSON rendering of the type description with default values left out, keys in
//! a fixed order, Python's `json.dumps` separators (`", "` and `": "`), and the referenced types
//! sorted by name. rmw_zenoh (Jazzy and later) puts the hash in every key expression and
//! liveliness token, so a publisher with a wrong hash is invisible to a ROS subscriber.

use sha2::{Digest, Sha256};

/// `type_description_interfaces/msg/FieldType` ids of the field types our messages use.
pub mod field_type {
    pub const NESTED_TYPE: u8 = 1;
    pub const UINT8: u8 = 3;
    pub const INT32: u8 = 6;
    pub const UINT32: u8 = 7;
    pub const FLOAT: u8 = 10;
    pub const STRING: u8 = 17;
    /// An unbounded sequence adds 144 to the element's id (`uint8[]` is 147).
    pub const UNBOUNDED_SEQUENCE: u8 = 144;
}

/// One field of a message: its name, type id and, for a nested type, the type's name.
/// Capacities are 0: none of our fields is an array, a bounded sequence or a bounded string.
#[derive(Clone, Copy, Debug)]
pub struct Field {
    pub name: &'static str,
    pub type_id: u8,
    pub nested_type_name: &'static str,
}

impl Field {
    pub const fn new(name: &'static str, type_id: u8) -> Self {
        Self {
            name,
            type_id,
            nested_type_name: "",
        }
    }

    pub const fn nested(name: &'static str, type_name: &'static str) -> Self {
        Self {
            name,
            type_id: field_type::NESTED_TYPE,
            nested_type_name: type_name,
        }
    }
}

/// A message's own description: its fully qualified name (`pkg/msg/Name`) and fields.
#[derive(Clone, Copy, Debug)]
pub struct TypeDescription {
    pub type_name: &'static str,
    pub fields: &'static [Field],
}

fn json_string(out: &mut String, s: &str) {
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 || !c.is_ascii() => out.push_str(&format!("\\u{:04x}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
}

fn json_individual(out: &mut String, t: &TypeDescription) {
    out.push_str("{\"type_name\": ");
    json_string(out, t.type_name);
    out.push_str(", \"fields\": [");
    for (i, f) in t.fields.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        out.push_str("{\"name\": ");
        json_string(out, f.name);
        out.push_str(&format!(
            ", \"type\": {{\"type_id\": {}, \"capacity\": 0, \"string_capacity\": 0, \"nested_type_name\": ",
            f.type_id
        ));
        json_string(out, f.nested_type_name);
        out.push_str("}}");
    }
    out.push_str("]}");
}

/// The exact text that is hashed: `{"type_description": ..., "referenced_type_descriptions": [...]}`.
/// `referenced` must hold every type reachable from `top` (any order; they are sorted here).
pub fn hashable_json(top: &TypeDescription, referenced: &[TypeDescription]) -> String {
    let mut refs: Vec<&TypeDescription> = referenced.iter().collect();
    refs.sort_by_key(|t| t.type_name);
    refs.dedup_by_key(|t| t.type_name);
    let mut out = String::from("{\"type_description\": ");
    json_individual(&mut out, top);
    out.push_str(", \"referenced_type_descriptions\": [");
    for (i, t) in refs.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        json_individual(&mut out, t);
    }
    out.push_str("]}");
    out
}

/// `RIHS01_<64 hex digits>`.
pub fn type_hash(top: &TypeDescription, referenced: &[TypeDescription]) -> String {
    let digest = Sha256::digest(hashable_json(top, referenced).as_bytes());
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    format!("RIHS01_{hex}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_has_python_separators_and_key_order() {
        const T: TypeDescription = TypeDescription {
            type_name: "a/msg/B",
            fields: &[Field::new("x", field_type::INT32)],
        };
        assert_eq!(
            hashable_json(&T, &[]),
            "{\"type_description\": {\"type_name\": \"a/msg/B\", \"fields\": [{\"name\": \"x\", \"type\": \
             {\"type_id\": 6, \"capacity\": 0, \"string_capacity\": 0, \"nested_type_name\": \"\"}}]}, \
             \"referenced_type_descriptions\": []}"
        );
    }
}
