//! TOML configuration files (flight configurations, training configurations): one form of
//! error for every file, `FILE: key `a.b`: message`.

/// Deserialises a TOML configuration; a bad or unknown key is `FILE: key `a.b`: message`.
/// The caller's own checks use the same form (see [`bad_key`]).
///
/// # Errors
/// The key and what is wrong with it.
pub fn parse_toml<T: serde::de::DeserializeOwned>(text: &str, file: &str) -> Result<T, String> {
    serde_path_to_error::deserialize(toml::Deserializer::new(text))
        .map_err(|e| bad_key(file, &e.path().to_string(), e.inner().message()))
}

/// A configuration error naming the file and the key.
pub fn bad_key(file: &str, key: &str, message: impl std::fmt::Display) -> String {
    format!("{file}: key `{key}`: {message}")
}
