//! JWT bearer tokens verified against configured public keys (`--auth-jwt-key`), or against
//! the identity provider's JSON Web Key Set fetched over HTTPS (`--auth-jwks-url`, see
//! [`crate::jwks`]; a token's `kid` then selects its key).
//!
//! A site with an identity provider (Keycloak, Azure AD, a hospital's own OIDC server) issues
//! signed JSON Web Tokens; the services verify them with the provider's **public** key(s), one
//! PEM file that may hold several keys (a rotation: the old and the new key side by side).
//! Accepted: RSA keys (RS256/384/512, PS256/384/512), EC keys (ES256, ES384), Ed25519 (EdDSA); the
//! algorithm comes from the key, never from the token alone, so `none` and HMAC tokens (the
//! "algorithm confusion" attacks) are refused.
//!
//! Claims: `exp` is required (60 s leeway), `nbf` is honoured, `iss` and `aud` are checked when
//! `--auth-jwt-issuer` / `--auth-jwt-audience` are set. The identity is `sub` (at most
//! [`crate::auth::MAX_IDENTITY_LEN`] printable ASCII characters: it is logged). Scopes come from
//! `scope` (space-separated, RFC 8693) or `scp` (a string or an array of strings); a scope is
//! `stream`, `read`, `train`, `admin`, optionally prefixed `capsule:` or `capsule.`; other
//! scopes of the provider (`openid`, `profile`) are ignored.

use std::collections::BTreeSet;
use std::fmt;
use std::path::{Path, PathBuf};

use jsonwebtoken::{Algorithm, DecodingKey, Validation};
use serde::Deserialize;

use crate::auth::{Identity, MAX_IDENTITY_LEN, Scope};

/// Where the JWT verifier's keys and expectations come from.
#[derive(Debug, Clone)]
pub struct JwtConfig {
    /// The public key(s) tokens must be signed with.
    pub keys: JwtKeys,
    /// The `iss` every token must carry, if set.
    pub issuer: Option<String>,
    /// An `aud` every token must list, if set.
    pub audience: Option<String>,
}

/// Where the verification keys come from.
#[derive(Debug, Clone)]
pub enum JwtKeys {
    /// A PEM file of public keys (`--auth-jwt-key`), re-read when it changes.
    Pem(PathBuf),
    /// The identity provider's JSON Web Key Set (`--auth-jwks-url`), fetched and kept fresh.
    Jwks(crate::jwks::JwksKeys),
}

impl JwtKeys {
    /// The PEM file, if the keys come from one (for the reload watcher).
    pub fn file(&self) -> Option<&Path> {
        match self {
            JwtKeys::Pem(p) => Some(p),
            JwtKeys::Jwks(_) => None,
        }
    }
}

/// One verification key: the algorithms it takes, and its key id when it came from a JWKS.
pub(crate) struct Key {
    pub(crate) key: DecodingKey,
    pub(crate) algorithms: Vec<Algorithm>,
    pub(crate) kind: &'static str,
    pub(crate) kid: Option<String>,
}

impl fmt::Debug for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Key")
            .field("kind", &self.kind)
            .field("kid", &self.kid)
            .field("algorithms", &self.algorithms)
            .finish()
    }
}

enum Keys {
    Fixed(Vec<Key>),
    Jwks(crate::jwks::JwksKeys),
}

/// Verifies JWTs against a set of public keys.
pub struct JwtVerifier {
    keys: Keys,
    issuer: Option<String>,
    audience: Option<String>,
}

impl fmt::Debug for JwtVerifier {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut d = f.debug_struct("JwtVerifier");
        match &self.keys {
            Keys::Fixed(keys) => d.field("keys", &keys.iter().map(|k| k.kind).collect::<Vec<_>>()),
            Keys::Jwks(jwks) => d.field("jwks", jwks),
        }
        .field("issuer", &self.issuer)
        .field("audience", &self.audience)
        .finish()
    }
}

/// Largest JWT accepted, bytes (a provider's token is 1-2 KB; this bounds the work a stranger's
/// header can ask for).
pub const MAX_JWT_BYTES: usize = 16 * 1024;

fn pem_blocks(text: &str) -> Vec<String> {
    let mut blocks = Vec::new();
    let mut current: Option<String> = None;
    for line in text.lines() {
        let line = line.trim();
        if line.starts_with("-----BEGIN ") {
            current = Some(String::new());
        }
        if let Some(block) = current.as_mut() {
            block.push_str(line);
            block.push('\n');
        }
        if line.starts_with("-----END ")
            && let Some(block) = current.take()
        {
            blocks.push(block);
        }
    }
    blocks
}

fn key_of(pem: &str) -> Result<Key, String> {
    let bytes = pem.as_bytes();
    if pem.contains("PRIVATE KEY") {
        return Err("holds a PRIVATE key: give the provider's PUBLIC key (`openssl pkey -pubout`)".into());
    }
    if let Ok(key) = DecodingKey::from_ec_pem(bytes) {
        return Ok(Key { key, algorithms: vec![Algorithm::ES256, Algorithm::ES384], kind: "ec", kid: None });
    }
    if let Ok(key) = DecodingKey::from_ed_pem(bytes) {
        return Ok(Key { key, algorithms: vec![Algorithm::EdDSA], kind: "ed25519", kid: None });
    }
    if let Ok(key) = DecodingKey::from_rsa_pem(bytes) {
        use Algorithm::*;
        return Ok(Key { key, algorithms: vec![RS256, RS384, RS512, PS256, PS384, PS512], kind: "rsa", kid: None });
    }
    Err("a PEM block is not an RSA, EC or Ed25519 public key".into())
}

#[derive(Deserialize)]
#[serde(untagged)]
enum StrOrList {
    One(String),
    Many(Vec<String>),
}

#[derive(Deserialize)]
struct Claims {
    sub: Option<String>,
    scope: Option<String>,
    scp: Option<StrOrList>,
}

fn scope_named(name: &str) -> Option<Scope> {
    let bare = name.strip_prefix("capsule:").or_else(|| name.strip_prefix("capsule.")).unwrap_or(name);
    Scope::parse(bare)
}

/// Whether `token` has the shape of a JWT (three base64url parts).
pub fn looks_like_jwt(token: &str) -> bool {
    token.split('.').count() == 3
        && token.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_' || b == b'.')
}

impl JwtVerifier {
    /// Parses the keys of a PEM text (every block must be a public key).
    pub fn from_pem(text: &str, issuer: Option<String>, audience: Option<String>) -> Result<Self, String> {
        let blocks = pem_blocks(text);
        if blocks.is_empty() {
            return Err("no PEM block (`-----BEGIN PUBLIC KEY-----`) found".into());
        }
        let keys = blocks
            .iter()
            .enumerate()
            .map(|(i, b)| key_of(b).map_err(|e| format!("key {}: {e}", i + 1)))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self { keys: Keys::Fixed(keys), issuer, audience })
    }

    /// Verifies against the keys of a JWKS (selected by the token's `kid`).
    pub fn from_jwks(jwks: crate::jwks::JwksKeys, issuer: Option<String>, audience: Option<String>) -> Self {
        Self { keys: Keys::Jwks(jwks), issuer, audience }
    }

    /// Reads the keys of `config`.
    pub fn load(config: &JwtConfig) -> Result<Self, String> {
        let path: &Path = match &config.keys {
            JwtKeys::Pem(path) => path,
            JwtKeys::Jwks(jwks) => {
                return Ok(Self::from_jwks(jwks.clone(), config.issuer.clone(), config.audience.clone()));
            }
        };
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read the JWT public key file {}: {e}", path.display()))?;
        Self::from_pem(&text, config.issuer.clone(), config.audience.clone())
            .map_err(|e| format!("JWT public key file {}: {e}", path.display()))
    }

    fn validation(&self, algorithms: &[Algorithm]) -> Validation {
        let mut v = Validation::new(algorithms[0]);
        v.algorithms = algorithms.to_vec();
        v.set_required_spec_claims(&["exp", "sub"]);
        v.validate_nbf = true;
        match &self.issuer {
            Some(iss) => v.set_issuer(&[iss]),
            None => v.iss = None,
        }
        match &self.audience {
            Some(aud) => v.set_audience(&[aud]),
            None => v.validate_aud = false,
        }
        v
    }

    /// The identity a token proves, or why it proves none (a message for the client).
    pub fn verify(&self, token: &str) -> Result<Identity, String> {
        if token.len() > MAX_JWT_BYTES {
            return Err(format!("the JWT is longer than {MAX_JWT_BYTES} bytes"));
        }
        let header = jsonwebtoken::decode_header(token).map_err(|e| format!("the JWT is malformed ({e})"))?;
        let held;
        let keys: &[Key] = match &self.keys {
            Keys::Fixed(keys) => keys,
            Keys::Jwks(jwks) => {
                held = jwks.keys();
                &held
            }
        };
        // A key set names its keys: a token naming one is tried against that key only. (A PEM
        // file names none: every key of the token's algorithm is tried.)
        let named: Vec<&Key> = match (&self.keys, &header.kid) {
            (Keys::Jwks(jwks), Some(kid)) => {
                let named: Vec<&Key> = keys.iter().filter(|k| k.kid.as_deref() == Some(kid.as_str())).collect();
                if named.is_empty() {
                    jwks.unknown_kid();
                    return Err(jwks.unknown_kid_message(kid, keys));
                }
                named
            }
            _ => keys.iter().collect(),
        };
        let mut last = None;
        for key in named.into_iter().filter(|k| k.algorithms.contains(&header.alg)) {
            match jsonwebtoken::decode::<Claims>(token, &key.key, &self.validation(&key.algorithms)) {
                Ok(data) => return identity_of(data.claims),
                Err(e) => {
                    use jsonwebtoken::errors::ErrorKind as K;
                    let said = match e.kind() {
                        K::InvalidSignature => None,
                        K::ExpiredSignature => {
                            Some("the JWT has expired: get a new one from the identity provider".to_string())
                        }
                        K::ImmatureSignature => Some("the JWT is not valid yet (`nbf` is in the future)".to_string()),
                        K::InvalidIssuer => Some(format!(
                            "the JWT's issuer (`iss`) is not the configured {:?}",
                            self.issuer.as_deref().unwrap_or("")
                        )),
                        K::InvalidAudience => Some(format!(
                            "the JWT's audience (`aud`) does not list the configured {:?}",
                            self.audience.as_deref().unwrap_or("")
                        )),
                        K::MissingRequiredClaim(c) => Some(format!("the JWT lacks the `{c}` claim")),
                        other => Some(format!("the JWT is not acceptable ({other:?})")),
                    };
                    // A signature that does not match may match the next key of a rotation.
                    if let Some(s) = said {
                        return Err(s);
                    }
                    last = Some(e);
                }
            }
        }
        Err(match last {
            Some(_) => "the JWT's signature matches none of the configured public keys".to_string(),
            None => format!(
                "the JWT is signed with {:?}, which no configured key takes (keys: {})",
                header.alg,
                keys.iter().map(|k| k.kind).collect::<Vec<_>>().join(", ")
            ),
        })
    }
}

fn identity_of(claims: Claims) -> Result<Identity, String> {
    let name = claims.sub.unwrap_or_default();
    if name.is_empty() || name.len() > MAX_IDENTITY_LEN || !name.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(format!(
            "the JWT's subject (`sub`) must be 1 to {MAX_IDENTITY_LEN} printable ASCII characters without spaces"
        ));
    }
    let mut names: Vec<String> = Vec::new();
    if let Some(s) = claims.scope {
        names.extend(s.split_whitespace().map(str::to_string));
    }
    match claims.scp {
        Some(StrOrList::One(s)) => names.extend(s.split_whitespace().map(str::to_string)),
        Some(StrOrList::Many(v)) => names.extend(v),
        None => {}
    }
    let scopes: BTreeSet<Scope> = names.iter().filter_map(|n| scope_named(n)).collect();
    Ok(Identity { name, scopes })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use jsonwebtoken::{EncodingKey, Header, encode};
    use serde_json::json;

    use super::*;

    fn now() -> u64 {
        jsonwebtoken::get_current_timestamp()
    }

    struct Provider {
        private: EncodingKey,
        public_pem: String,
    }

    fn provider(alg: &'static rcgen::SignatureAlgorithm) -> Provider {
        let pair = rcgen::KeyPair::generate_for(alg).unwrap();
        let private = if std::ptr::eq(alg, &rcgen::PKCS_ED25519) {
            EncodingKey::from_ed_pem(pair.serialize_pem().as_bytes()).unwrap()
        } else {
            EncodingKey::from_ec_pem(pair.serialize_pem().as_bytes()).unwrap()
        };
        Provider { private, public_pem: pair.public_key_pem() }
    }

    fn sign(p: &Provider, alg: Algorithm, claims: serde_json::Value) -> String {
        encode(&Header::new(alg), &claims, &p.private).unwrap()
    }

    #[test]
    fn a_signed_token_names_its_subject_and_scopes() {
        let idp = provider(&rcgen::PKCS_ECDSA_P256_SHA256);
        let v =
            JwtVerifier::from_pem(&idp.public_pem, Some("https://idp.example".into()), Some("capsule".into())).unwrap();
        let claims = json!({"sub": "ward-3", "exp": now() + 600, "iss": "https://idp.example",
            "aud": ["capsule", "other"], "scope": "openid capsule:stream read"});
        let id = v.verify(&sign(&idp, Algorithm::ES256, claims)).unwrap();
        assert_eq!(id.name, "ward-3");
        assert_eq!(id.scopes, BTreeSet::from([Scope::Stream, Scope::Read]));
        // `scp` as an array (Azure, Okta).
        let claims = json!({"sub": "ci", "exp": now() + 600, "iss": "https://idp.example", "aud": "capsule",
            "scp": ["train"]});
        assert_eq!(v.verify(&sign(&idp, Algorithm::ES256, claims)).unwrap().scopes, BTreeSet::from([Scope::Train]));
    }

    #[test]
    fn forged_expired_and_misaddressed_tokens_are_refused_with_the_reason() {
        let idp = provider(&rcgen::PKCS_ECDSA_P256_SHA256);
        let stranger = provider(&rcgen::PKCS_ECDSA_P256_SHA256);
        let v = JwtVerifier::from_pem(&idp.public_pem, Some("idp".into()), Some("capsule".into())).unwrap();
        let good = json!({"sub": "a", "exp": now() + 600, "iss": "idp", "aud": "capsule", "scope": "stream"});
        let e = v.verify(&sign(&stranger, Algorithm::ES256, good.clone())).unwrap_err();
        assert!(e.contains("matches none"), "{e}");
        let mut c = good.clone();
        c["exp"] = json!(now() - 3600);
        assert!(v.verify(&sign(&idp, Algorithm::ES256, c)).unwrap_err().contains("expired"));
        let mut c = good.clone();
        c["iss"] = json!("evil");
        assert!(v.verify(&sign(&idp, Algorithm::ES256, c)).unwrap_err().contains("issuer"));
        let mut c = good.clone();
        c["aud"] = json!("elsewhere");
        assert!(v.verify(&sign(&idp, Algorithm::ES256, c)).unwrap_err().contains("audience"));
        let mut c = good.clone();
        c.as_object_mut().unwrap().remove("exp");
        assert!(v.verify(&sign(&idp, Algorithm::ES256, c)).unwrap_err().contains("`exp`"));
        let mut c = good.clone();
        c["sub"] = json!("a name with spaces");
        assert!(v.verify(&sign(&idp, Algorithm::ES256, c)).unwrap_err().contains("subject"));
        // HMAC with the public key as the secret (algorithm confusion) and `none`.
        let hs = encode(&Header::new(Algorithm::HS256), &good, &EncodingKey::from_secret(idp.public_pem.as_bytes()))
            .unwrap();
        assert!(v.verify(&hs).unwrap_err().contains("HS256"), "{}", v.verify(&hs).unwrap_err());
        let none_header = "eyJhbGciOiJub25lIiwidHlwIjoiSldUIn0"; // {"alg":"none","typ":"JWT"}
        let body = sign(&idp, Algorithm::ES256, good).split('.').nth(1).unwrap().to_string();
        assert!(v.verify(&format!("{none_header}.{body}.")).is_err());
        assert!(v.verify("a.b.c").unwrap_err().contains("malformed"));
        assert!(v.verify(&"x".repeat(MAX_JWT_BYTES + 1)).is_err());
    }

    #[test]
    fn a_key_file_may_hold_the_old_and_the_new_key_of_a_rotation() {
        let old = provider(&rcgen::PKCS_ECDSA_P256_SHA256);
        let new = provider(&rcgen::PKCS_ED25519);
        let v = JwtVerifier::from_pem(&format!("{}\n{}", old.public_pem, new.public_pem), None, None).unwrap();
        let c = json!({"sub": "a", "exp": now() + 600, "scope": "admin"});
        assert_eq!(v.verify(&sign(&old, Algorithm::ES256, c.clone())).unwrap().name, "a");
        assert_eq!(v.verify(&sign(&new, Algorithm::EdDSA, c)).unwrap().name, "a");
        assert!(format!("{v:?}").contains("ed25519"));
        let private = rcgen::KeyPair::generate().unwrap().serialize_pem();
        assert!(JwtVerifier::from_pem(&private, None, None).unwrap_err().contains("PRIVATE"));
        assert!(JwtVerifier::from_pem("nothing", None, None).unwrap_err().contains("no PEM"));
        assert!(looks_like_jwt("a.b.c") && !looks_like_jwt("plain-token") && !looks_like_jwt("a.b c.d"));
    }
}
