//! Serde helpers that keep f64 values exact in JSON: written as their
//! shortest round-trip decimal string (`"0.0001"`, `"-inf"`), read back with
//! Rust's correctly rounded parser. serde_json's own float parsing (without its
//! `float_roundtrip` feature) may land one ulp off, and a resumed run must
//! continue from the very same values.

use serde::{Deserialize, Deserializer, Serializer};

/// `#[serde(with = "exact::f64s")]`.
pub mod f64s {
    use super::*;

    /// Writes `v` as a string.
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&format!("{v:?}"))
    }

    /// Reads a string written by [`serialize`].
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(|_| serde::de::Error::custom(format!("expected a number as a string, found {s:?}")))
    }
}

/// `#[serde(with = "exact::opt_f64s")]`: `None` as null.
pub mod opt_f64s {
    use super::*;

    /// Writes `v` as a string or null.
    pub fn serialize<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(v) => s.serialize_str(&format!("{v:?}")),
            None => s.serialize_none(),
        }
    }

    /// Reads what [`serialize`] wrote.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
        match Option::<String>::deserialize(d)? {
            Some(s) => s.parse().map(Some).map_err(|_| serde::de::Error::custom(format!("expected a number as a string, found {s:?}"))),
            None => Ok(None),
        }
    }
}
