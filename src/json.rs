//! JSON objects that must be objects.
//!
//! serde's derived `Deserialize` for a struct also accepts a JSON *array*
//! of its fields in order (`"baseline": []`, `"track": [[0], [0], [20]]`),
//! a form no client means and no schema documents. The fields of request
//! types that hold a struct use these helpers so that only an object (or,
//! for an `Option`, `null`) is taken; errors inside still name their path,
//! because the inner struct is read from the same map access.
//!
//! Also [`Xy`], how the documents write a pair, for the OpenAPI schema.

use std::fmt;
use std::marker::PhantomData;

use serde::de::value::{MapAccessDeserializer, SeqAccessDeserializer};
use serde::de::{Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};

/// A struct read from a JSON object only.
struct Object<T>(PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for Object<T> {
    type Value = T;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an object")
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<T, A::Error> {
        T::deserialize(MapAccessDeserializer::new(map))
    }
}

/// `Option<T>` from an object or `null`, never an array.
pub fn optional_object<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    struct Optional<T>(PhantomData<T>);
    impl<'de, T: Deserialize<'de>> Visitor<'de> for Optional<T> {
        type Value = Option<T>;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("an object or null")
        }
        fn visit_none<E>(self) -> Result<Option<T>, E> {
            Ok(None)
        }
        fn visit_unit<E>(self) -> Result<Option<T>, E> {
            Ok(None)
        }
        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Option<T>, D::Error> {
            d.deserialize_map(Object(PhantomData)).map(Some)
        }
    }
    d.deserialize_option(Optional(PhantomData))
}

/// `T` from an object only.
pub fn object<'de, D, T>(d: D) -> Result<T, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    d.deserialize_map(Object(PhantomData))
}

/// `Vec<T>` of objects only.
pub fn objects<'de, D, T>(d: D) -> Result<Vec<T>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    d.deserialize_seq(Objects(PhantomData))
}

/// `Option<Vec<T>>` of objects only, or `null`.
pub fn optional_objects<'de, D, T>(d: D) -> Result<Option<Vec<T>>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    struct Optional<T>(PhantomData<T>);
    impl<'de, T: Deserialize<'de>> Visitor<'de> for Optional<T> {
        type Value = Option<Vec<T>>;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("an array of objects or null")
        }
        fn visit_none<E>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_unit<E>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
            d.deserialize_seq(Objects(PhantomData)).map(Some)
        }
    }
    d.deserialize_option(Optional(PhantomData))
}

struct Objects<T>(PhantomData<T>);

/// One element of an array, read as an object.
struct Element<T>(T);

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Element<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        object(d).map(Element)
    }
}

impl<'de, T: Deserialize<'de>> Visitor<'de> for Objects<T> {
    type Value = Vec<T>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of objects")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<Vec<T>, A::Error> {
        let items: Vec<Element<T>> = Deserialize::deserialize(SeqAccessDeserializer::new(seq))?;
        Ok(items.into_iter().map(|e| e.0).collect())
    }
}

/// A pair `[x, y]`: a point (mm) or a tip rate (mm/s, mm/s²), as the
/// report writes every pair. Only its schema is needed: the pairs
/// themselves are `[f64; 2]`, which the schema derive cannot bound to two
/// items.
pub struct Xy;

impl utoipa::PartialSchema for Xy {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, Type};
        ArrayBuilder::new()
            .items(ObjectBuilder::new().schema_type(Type::Number))
            .min_items(Some(2))
            .max_items(Some(2))
            .description(Some("[x, y]"))
            .into()
    }
}

impl utoipa::ToSchema for Xy {}

#[cfg(test)]
mod tests {
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        #[serde(default)]
        a: f64,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        #[serde(default, deserialize_with = "super::optional_object")]
        inner: Option<Inner>,
        #[serde(default, deserialize_with = "super::objects")]
        list: Vec<Inner>,
    }

    fn parse(text: &str) -> Result<Outer, String> {
        let mut de = serde_json::Deserializer::from_str(text);
        serde_path_to_error::deserialize(&mut de).map_err(|e| e.to_string())
    }

    #[test]
    fn structs_come_from_objects_only_and_errors_keep_their_path() {
        assert_eq!(
            parse(r#"{"inner": {"a": 1}, "list": [{"a": 2}]}"#).unwrap(),
            Outer {
                inner: Some(Inner { a: 1.0 }),
                list: vec![Inner { a: 2.0 }]
            }
        );
        assert_eq!(parse(r#"{"inner": null}"#).unwrap().inner, None);
        assert!(parse(r#"{"inner": []}"#)
            .unwrap_err()
            .contains("expected an object"));
        assert!(parse(r#"{"list": [[1]]}"#)
            .unwrap_err()
            .contains("expected an object"));
        let e = parse(r#"{"inner": {"a": "x"}}"#).unwrap_err();
        assert!(e.starts_with("inner.a:"), "{e}");
        let e = parse(r#"{"list": [{"a": 1}, {"b": 1}]}"#).unwrap_err();
        assert!(e.starts_with("list[1]"), "{e}");
    }
}
