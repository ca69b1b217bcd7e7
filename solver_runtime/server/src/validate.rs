//! The check of a request: one streaming pass with serde's visitors that names its first fault (wrong
//! type, unknown or duplicate key, missing field) without building a JSON tree or storing a number,
//! so a large malformed request costs its text and no more. A valid `Run` is then read by the typed
//! fast path (`protocol::parse_typed`), which stores its vectors.
//!
//! A fault is recorded and the rest of the document is still read (as `Skip`), so a syntax
//! error or a nesting beyond 128 anywhere in the text is reported before it, as a parser that first
//! reads the whole document would.

use std::cell::RefCell;
use std::fmt;

use serde::de::{Deserialize, DeserializeSeed, Deserializer, MapAccess, SeqAccess, Visitor};

use crate::protocol::{shown, MAX_NAMES_SHOWN};

/// What a valid document asks for (a `Run`'s data is read by the fast path).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Asks {
    /// `{"Ping":..}`
    Ping,
    /// `{"Kill":..}`
    Kill,
    /// `{"Run":{..}}`, valid
    Run,
}

/// The first fault found in a well-formed document, if any.
#[derive(Default)]
pub(crate) struct Faults(RefCell<Option<String>>);

impl Faults {
    fn record(&self, message: String) {
        let mut first = self.0.borrow_mut();
        if first.is_none() {
            *first = Some(message);
        }
    }

    pub(crate) fn take(&self) -> Option<String> {
        self.0.borrow_mut().take()
    }
}

/// Any value, read and dropped. Unlike serde's `IgnoredAny` (which serde_json skips without counting
/// depth) it goes through `deserialize_any`, so serde_json's nesting limit of 128 applies.
struct Skip;

impl<'de> Deserialize<'de> for Skip {
    fn deserialize<D: Deserializer<'de>>(de: D) -> Result<Skip, D::Error> {
        de.deserialize_any(Kind).map(|_| Skip)
    }
}

/// What a value turned out to be, in words for an error message.
struct Found(&'static str);

/// Consumes any value and says what it was (the rest of a faulty value is only read).
struct Kind;

impl<'de> Visitor<'de> for Kind {
    type Value = Found;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("any JSON value")
    }
    fn visit_bool<E>(self, _: bool) -> Result<Found, E> {
        Ok(Found("a boolean"))
    }
    fn visit_i64<E>(self, _: i64) -> Result<Found, E> {
        Ok(Found("a number"))
    }
    fn visit_u64<E>(self, _: u64) -> Result<Found, E> {
        Ok(Found("a number"))
    }
    fn visit_f64<E>(self, _: f64) -> Result<Found, E> {
        Ok(Found("a number"))
    }
    fn visit_str<E>(self, _: &str) -> Result<Found, E> {
        Ok(Found("a string"))
    }
    fn visit_unit<E>(self) -> Result<Found, E> {
        Ok(Found("null"))
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Found, A::Error> {
        while seq.next_element::<Skip>()?.is_some() {}
        Ok(Found("an array"))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Found, A::Error> {
        while map.next_entry::<Skip, Skip>()?.is_some() {}
        Ok(Found("an object"))
    }
}

/// Inside an `impl<'de> Visitor<'de>`, the visits of the JSON kinds the visitor does not accept,
/// named `boolean`, `number`, `string`, `null`, `array` and `object`: each hands the visitor's own
/// `wrong` what it found, in words (an array or object is read to its end first, so the rest of the
/// document is still checked).
macro_rules! refuse {
    ($($kind:ident),+) => {
        $(refuse!(@$kind);)+
    };
    (@boolean) => {
        fn visit_bool<E>(self, _: bool) -> Result<Self::Value, E> {
            self.wrong("a boolean")
        }
    };
    (@number) => {
        fn visit_i64<E>(self, _: i64) -> Result<Self::Value, E> {
            self.wrong("a number")
        }
        fn visit_u64<E>(self, _: u64) -> Result<Self::Value, E> {
            self.wrong("a number")
        }
        fn visit_f64<E>(self, _: f64) -> Result<Self::Value, E> {
            self.wrong("a number")
        }
    };
    (@string) => {
        fn visit_str<E>(self, _: &str) -> Result<Self::Value, E> {
            self.wrong("a string")
        }
    };
    (@null) => {
        fn visit_unit<E>(self) -> Result<Self::Value, E> {
            self.wrong("null")
        }
    };
    (@array) => {
        fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<Self::Value, A::Error> {
            let Found(what) = Kind.visit_seq(seq)?;
            self.wrong(what)
        }
    };
    (@object) => {
        fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
            let Found(what) = Kind.visit_map(map)?;
            self.wrong(what)
        }
    };
}

/// Each visitor below as its own seed: the value is read with `deserialize_any`, so the visitor sees
/// whichever kind it is and can name a wrong one.
macro_rules! seeds_by_visiting {
    ($($visitor:ty),+) => {
        $(impl<'de> DeserializeSeed<'de> for $visitor {
            type Value = <Self as Visitor<'de>>::Value;
            fn deserialize<D: Deserializer<'de>>(self, de: D) -> Result<Self::Value, D::Error> {
                de.deserialize_any(self)
            }
        })+
    };
}

seeds_by_visiting!(
    Number<'_>,
    Vector<'_>,
    RunBody<'_>,
    PenaltyOrType<'_>,
    RequestSeed<'_>
);

/// One number of a vector: `Some(x)`, or `None` with the fault recorded.
struct Number<'a> {
    faults: &'a Faults,
    name: &'a str,
    index: usize,
}

impl<'de> Visitor<'de> for Number<'_> {
    type Value = Option<f64>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a number")
    }
    fn visit_i64<E>(self, x: i64) -> Result<Option<f64>, E> {
        Ok(Some(x as f64))
    }
    fn visit_u64<E>(self, x: u64) -> Result<Option<f64>, E> {
        Ok(Some(x as f64))
    }
    fn visit_f64<E>(self, x: f64) -> Result<Option<f64>, E> {
        Ok(Some(x))
    }
    refuse!(boolean, string, null, array, object);
}

impl Number<'_> {
    fn wrong<E>(&self, found: &str) -> Result<Option<f64>, E> {
        self.faults.record(format!(
            "wrong type of '{}[{}]': expected a number, found {found}",
            self.name, self.index
        ));
        Ok(None)
    }
}

/// An array of numbers (or null: not given): `Some(())` when given; the numbers are checked, not stored.
struct Vector<'a> {
    faults: &'a Faults,
    name: &'a str,
}

impl<'de> Visitor<'de> for Vector<'_> {
    type Value = Option<()>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an array of numbers")
    }
    fn visit_unit<E>(self) -> Result<Self::Value, E> {
        Ok(None)
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let mut index = 0;
        while seq
            .next_element_seed(Number {
                faults: self.faults,
                name: self.name,
                index,
            })?
            .is_some()
        {
            index += 1;
        }
        Ok(Some(()))
    }
    refuse!(boolean, number, string, object);
}

impl Vector<'_> {
    fn wrong<E>(&self, found: &str) -> Result<Option<()>, E> {
        self.faults.record(format!(
            "wrong type of '{}': expected an array of numbers, found {found}",
            self.name
        ));
        Ok(None)
    }
}

/// The body of `Run`.
struct RunBody<'a>(&'a Faults);

const RUN_FIELDS: [&str; 4] = [
    "parameter",
    "initial_guess",
    "initial_lagrange_multipliers",
    "initial_penalty",
];

impl<'de> Visitor<'de> for RunBody<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an object")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<(), A::Error> {
        let faults = self.0;
        let mut seen = [false; 4];
        let mut have_parameter = false;
        while let Some(key) = map.next_key::<std::borrow::Cow<'de, str>>()? {
            let field = RUN_FIELDS.iter().position(|f| *f == key);
            let Some(i) = field else {
                faults.record(format!(
                    "unknown field '{}' in Run: expected parameter, initial_guess, \
                     initial_lagrange_multipliers or initial_penalty",
                    shown(&key)
                ));
                map.next_value::<Skip>()?;
                continue;
            };
            if std::mem::replace(&mut seen[i], true) {
                faults.record(format!("duplicate key '{}' in Run", RUN_FIELDS[i]));
            }
            let name = RUN_FIELDS[i];
            match i {
                3 => {
                    map.next_value_seed(PenaltyOrType(faults))?;
                }
                _ => {
                    let given = map.next_value_seed(Vector { faults, name })?;
                    have_parameter |= i == 0 && given.is_some();
                }
            }
        }
        if !have_parameter {
            faults.record("missing field 'parameter' in Run".to_string());
        }
        Ok(())
    }
    refuse!(boolean, number, string, null, array);
}

impl RunBody<'_> {
    fn wrong<E>(&self, found: &str) -> Result<(), E> {
        self.0.record(format!(
            "wrong type of 'Run': expected an object with a 'parameter' array, found {found}"
        ));
        Ok(())
    }
}

/// `initial_penalty`: names a wrong type, then checks the number's value.
struct PenaltyOrType<'a>(&'a Faults);

impl<'de> Visitor<'de> for PenaltyOrType<'_> {
    type Value = Option<f64>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a number")
    }
    fn visit_unit<E>(self) -> Result<Option<f64>, E> {
        Ok(None)
    }
    fn visit_i64<E>(self, x: i64) -> Result<Option<f64>, E> {
        self.value(x as f64)
    }
    fn visit_u64<E>(self, x: u64) -> Result<Option<f64>, E> {
        self.value(x as f64)
    }
    fn visit_f64<E>(self, x: f64) -> Result<Option<f64>, E> {
        self.value(x)
    }
    refuse!(boolean, string, array, object);
}

impl PenaltyOrType<'_> {
    fn value<E>(&self, c: f64) -> Result<Option<f64>, E> {
        if c.is_finite() && c > 0.0 {
            return Ok(Some(c));
        }
        self.0.record(format!(
            "invalid 'initial_penalty': provided {c}, expected a positive finite number"
        ));
        Ok(None)
    }
    fn wrong<E>(&self, found: &str) -> Result<Option<f64>, E> {
        self.0.record(format!(
            "wrong type of 'initial_penalty': expected a number, found {found}"
        ));
        Ok(None)
    }
}

/// The whole request: an object with exactly one key, Run, Ping or Kill.
pub(crate) struct RequestSeed<'a>(pub(crate) &'a Faults);

impl<'de> Visitor<'de> for RequestSeed<'_> {
    type Value = Option<Asks>;
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("an object with one key (Run, Ping or Kill)")
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Option<Asks>, A::Error> {
        let faults = self.0;
        let mut keys: Vec<String> = Vec::new();
        let mut first = String::new();
        let mut count = 0usize;
        let mut request = None;
        while let Some(key) = map.next_key::<std::borrow::Cow<'de, str>>()? {
            count += 1;
            if count == 1 {
                first = key.to_string();
                request = match key.as_ref() {
                    "Ping" => map.next_value::<Skip>().map(|_| Some(Asks::Ping))?,
                    "Kill" => map.next_value::<Skip>().map(|_| Some(Asks::Kill))?,
                    "Run" => map
                        .next_value_seed(RunBody(faults))
                        .map(|()| Some(Asks::Run))?,
                    other => {
                        map.next_value::<Skip>()?;
                        keys.push(shown(other));
                        None
                    }
                };
                if request.is_some() {
                    keys.push(shown(&key));
                }
                continue;
            }
            map.next_value::<Skip>()?;
            if count == 2 && key == first {
                faults.record(format!("duplicate key '{}' in the request", shown(&key)));
            }
            if keys.len() < MAX_NAMES_SHOWN {
                keys.push(shown(&key));
            }
        }
        if count != 1 {
            let more = if count > MAX_NAMES_SHOWN { ", ..." } else { "" };
            faults.record(format!(
                "a request is an object with exactly one key (Run, Ping or Kill), found {count} keys {keys:?}{more}"
            ));
        } else if request.is_none() {
            faults.record(format!(
                "unknown request '{}': expected Run, Ping or Kill",
                keys[0]
            ));
        }
        Ok(request)
    }
    refuse!(boolean, number, string, null, array);
}

impl RequestSeed<'_> {
    fn wrong<E>(&self, found: &str) -> Result<Option<Asks>, E> {
        self.0.record(format!(
            "wrong type of request: expected an object with one key (Run, Ping or Kill), found {found}"
        ));
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use crate::protocol::parse_request;

    /// A value of each JSON kind, with the words a fault names it by.
    const KINDS: [(&str, &str); 8] = [
        ("true", "a boolean"),
        ("-1", "a number"),
        ("1", "a number"),
        ("1.5", "a number"),
        ("\"s\"", "a string"),
        ("null", "null"),
        ("[1]", "an array"),
        ("{\"a\":1}", "an object"),
    ];

    #[test]
    fn every_refused_kind_is_named_where_it_stands() {
        // (the request with V where the value goes, the kinds refused there, the message before "found").
        let places = [
            (
                "V",
                &["a boolean", "a number", "a string", "null", "an array"][..],
                "wrong type of request: expected an object with one key (Run, Ping or Kill)",
            ),
            (
                "{\"Run\":V}",
                &["a boolean", "a number", "a string", "null", "an array"][..],
                "wrong type of 'Run': expected an object with a 'parameter' array",
            ),
            (
                "{\"Run\":{\"parameter\":V}}",
                &["a boolean", "a number", "a string", "an object"][..],
                "wrong type of 'parameter': expected an array of numbers",
            ),
            (
                "{\"Run\":{\"parameter\":[V]}}",
                &["a boolean", "a string", "null", "an array", "an object"][..],
                "wrong type of 'parameter[0]': expected a number",
            ),
            (
                "{\"Run\":{\"parameter\":[1],\"initial_penalty\":V}}",
                &["a boolean", "a string", "an array", "an object"][..],
                "wrong type of 'initial_penalty': expected a number",
            ),
        ];
        for (template, refused, fault) in places {
            for (value, kind) in KINDS {
                let request = template.replace('V', value);
                let outcome = parse_request(request.as_bytes());
                if refused.contains(&kind) {
                    let error = outcome.expect_err(&request);
                    assert_eq!(error.message, format!("{fault}, found {kind}"), "{request}");
                } else if let Err(error) = outcome {
                    assert!(
                        !error.message.contains("wrong type"),
                        "{request}: {}",
                        error.message
                    );
                }
            }
        }
    }
}
