//! Bearer-token authentication and scope authorization, one tower layer for every service.
//!
//! A deployment lists its clients in a **token file** (`--auth-tokens`, `CAPSULE_AUTH_TOKENS`):
//! one line per token, `IDENTITY SCOPES sha256:HEX`, where `SCOPES` is a comma-separated subset
//! of [`Scope`]'s names and `HEX` the SHA-256 of the token (the file never holds a token
//! itself; `capsule token new` makes a token and its line). Blank lines and `#` comments are
//! ignored. A client sends `authorization: Bearer TOKEN` as request metadata.
//!
//! Every call but `grpc.health.v1.Health` needs a known token (`UNAUTHENTICATED` otherwise) whose
//! identity holds the call's scope ([`required_scope`]; `PERMISSION_DENIED` otherwise). The
//! caller's [`Identity`] is put in the request's extensions for the handlers. Without a token file
//! the layer lets everything through (the loopback development default). Tokens are compared by
//! their hashes in constant time; neither tokens nor hashes are logged.
//!
//! A site with an identity provider gives its public key(s) instead, or as well
//! (`--auth-jwt-key`, see [`crate::jwt`], or the provider's key set by URL, `--auth-jwks-url`,
//! see [`crate::jwks`]): a bearer token shaped like a JWT is then verified against them, any
//! other against the token file. Both files are re-read when they change
//! ([`crate::reload`], `--reload-interval-ms`): a token revoked in the file is refused from the
//! next call on, without a restart.

use std::collections::BTreeSet;
use std::fmt;
use std::path::Path;
use std::sync::Arc;
use std::task::{Context, Poll};

use sha2::{Digest, Sha256};
use tonic::codegen::http;

use crate::reload::Reloadable;

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Scope {
    /// Stream sessions: `Fusion.Localize`, `Preprocess.Process`, `MagneticLocalizer.*`.
    Stream,
    /// Read: `Fusion.GetInfo`, `Sessions.ListSessions` / `GetSession` / `WatchSession` /
    /// `ExportSession`, `Trainer.ListModels` / `GetModel`, server reflection.
    Read,
    /// Train and publish models: `Trainer.Train`.
    Train,
    /// Everything, including calls no other scope names (`Sessions.DeleteSession`, `ListAudit`).
    Admin,
}

impl Scope {
    /// Every scope, in order.
    pub const ALL: [Scope; 4] = [Scope::Stream, Scope::Read, Scope::Train, Scope::Admin];

    /// The name used in token files and messages.
    pub fn name(self) -> &'static str {
        match self {
            Scope::Stream => "stream",
            Scope::Read => "read",
            Scope::Train => "train",
            Scope::Admin => "admin",
        }
    }

    /// The scope called `name`.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }
}

impl fmt::Display for Scope {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The scope a gRPC method path (`/package.Service/Method`) needs; `None` for health, which
/// stays open (load balancers and probes have no token).
pub fn required_scope(path: &str) -> Option<Scope> {
    let (service, method) = path.trim_start_matches('/').split_once('/').unwrap_or((path, ""));
    match (service, method) {
        ("grpc.health.v1.Health", _) => None,
        ("grpc.reflection.v1.ServerReflection" | "grpc.reflection.v1alpha.ServerReflection", _) => Some(Scope::Read),
        ("capsule.v1.Fusion", "Localize") => Some(Scope::Stream),
        ("capsule.v1.Fusion", "GetInfo") => Some(Scope::Read),
        // Swaps the models every new session gets.
        ("capsule.v1.Fusion", "ReloadModels") => Some(Scope::Admin),
        ("capsule.v1.Sessions", "ListSessions" | "GetSession" | "WatchSession" | "ExportSession") => Some(Scope::Read),
        ("capsule.v1.Preprocess" | "capsule.v1.MagneticLocalizer", _) => Some(Scope::Stream),
        ("capsule.v1.Trainer", "Train") => Some(Scope::Train),
        ("capsule.v1.Trainer", "ListModels" | "GetModel") => Some(Scope::Read),
        _ => Some(Scope::Admin),
    }
}

/// Who called: the token file's identity and its scopes (in the request's extensions).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    /// The identity's name (not secret; may be logged).
    pub name: String,
    /// Its scopes.
    pub scopes: BTreeSet<Scope>,
}

impl Identity {
    /// Whether it may make a call needing `scope` (`admin` may make every call).
    pub fn allows(&self, scope: Scope) -> bool {
        self.scopes.contains(&scope) || self.scopes.contains(&Scope::Admin)
    }
}

#[derive(Clone)]
struct Entry {
    hash: [u8; 32],
    identity: Identity,
}

/// The tokens a service accepts (from a token file).
#[derive(Clone)]
pub struct Tokens {
    entries: Arc<Vec<Entry>>,
}

impl fmt::Debug for Tokens {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let names: Vec<&str> = self.entries.iter().map(|e| e.identity.name.as_str()).collect();
        f.debug_struct("Tokens").field("identities", &names).finish()
    }
}

/// The SHA-256 of a token, as the token file writes it (`sha256:` + 64 lowercase hex digits).
pub fn token_hash_line(token: &str) -> String {
    let digest = Sha256::digest(token.as_bytes());
    let mut hex = String::with_capacity(64);
    for b in digest {
        hex.push_str(&format!("{b:02x}"));
    }
    format!("sha256:{hex}")
}

fn parse_hash(field: &str) -> Option<[u8; 32]> {
    let hex = field.strip_prefix("sha256:")?;
    // Hex digits only: `from_str_radix` alone would take "+a" as 0x0a.
    if hex.len() != 64 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    let mut out = [0u8; 32];
    for (i, byte) in out.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(out)
}

/// Longest identity name accepted in a token file.
pub const MAX_IDENTITY_LEN: usize = 128;

impl Tokens {
    /// Parses a token file's text; an error names the line and what is wrong with it.
    pub fn parse(text: &str) -> Result<Self, String> {
        let mut entries = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let at = |what: String| format!("token file line {}: {what}", n + 1);
            let fields: Vec<&str> = line.split_whitespace().collect();
            let [name, scopes, hash] = fields[..] else {
                return Err(at(format!("expected `IDENTITY SCOPES sha256:HEX` (3 fields), found {}", fields.len())));
            };
            if name.len() > MAX_IDENTITY_LEN || !name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.@".contains(c)) {
                return Err(at(format!(
                    "identity {name:?}: use at most {MAX_IDENTITY_LEN} letters, digits, '-', '_', '.', '@'"
                )));
            }
            let mut set = BTreeSet::new();
            for s in scopes.split(',') {
                let scope = Scope::parse(s).ok_or_else(|| {
                    at(format!("unknown scope {s:?}; scopes are {}", Scope::ALL.map(Scope::name).join(", ")))
                })?;
                set.insert(scope);
            }
            let hash = parse_hash(hash).ok_or_else(|| {
                at("the third field must be `sha256:` and 64 hex digits (the token's SHA-256; `capsule token new` \
                    prints the line)"
                    .to_string())
            })?;
            if entries.iter().any(|e: &Entry| e.hash == hash) {
                return Err(at(format!("the token of {name} is listed twice")));
            }
            entries.push(Entry { hash, identity: Identity { name: name.to_string(), scopes: set } });
        }
        if entries.is_empty() {
            return Err("the token file lists no token: every call would be refused".into());
        }
        Ok(Self { entries: Arc::new(entries) })
    }

    /// Reads and parses a token file.
    pub fn load(path: &Path) -> Result<Self, String> {
        let text =
            std::fs::read_to_string(path).map_err(|e| format!("cannot read the token file {}: {e}", path.display()))?;
        Self::parse(&text).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// The identity of `token`, if it is listed (compared by hash, in constant time per entry).
    pub fn identify(&self, token: &str) -> Option<&Identity> {
        let digest: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        let mut found = None;
        for e in self.entries.iter() {
            let diff = e.hash.iter().zip(digest.iter()).fold(0u8, |acc, (a, b)| acc | (a ^ b));
            if diff == 0 {
                found = Some(&e.identity);
            }
        }
        found
    }
}

/// What a server accepts: a token file, JWT public keys, or both (read from files, swapped whole
/// on reload).
#[derive(Debug, Default)]
pub struct Credentials {
    /// Opaque tokens from the token file.
    pub tokens: Option<Tokens>,
    /// JWTs signed by the configured keys.
    pub jwt: Option<crate::jwt::JwtVerifier>,
}

impl Credentials {
    /// Reads the configured files (a server with neither has no authentication, and no
    /// `Credentials`).
    pub fn load(tokens: Option<&Path>, jwt: Option<&crate::jwt::JwtConfig>) -> Result<Self, String> {
        Ok(Self {
            tokens: tokens.map(Tokens::load).transpose()?,
            jwt: jwt.map(crate::jwt::JwtVerifier::load).transpose()?,
        })
    }

    /// Decides a call to `path` with the `authorization` header value `header`.
    pub fn authorize(&self, path: &str, header: Option<&str>) -> Result<Option<Identity>, tonic::Status> {
        let Some(scope) = required_scope(path) else { return Ok(None) };
        let Some(header) = header else {
            return Err(tonic::Status::unauthenticated(format!(
                "{path} needs a bearer token: send the metadata `authorization: Bearer <token>` (a token from the \
                 deployment's identity provider, or one its administrator issued with `capsule token new`)"
            )));
        };
        let token =
            header.strip_prefix("Bearer ").or_else(|| header.strip_prefix("bearer ")).map(str::trim).ok_or_else(
                || tonic::Status::unauthenticated("the authorization metadata must be `Bearer <token>`".to_string()),
            )?;
        let identity = match (&self.jwt, &self.tokens) {
            (Some(jwt), _) if crate::jwt::looks_like_jwt(token) => {
                jwt.verify(token).map_err(tonic::Status::unauthenticated)?
            }
            (_, Some(tokens)) => tokens.identify(token).cloned().ok_or_else(|| {
                tonic::Status::unauthenticated(
                    "the bearer token is not recognised (mistyped, revoked, or issued by another deployment)"
                        .to_string(),
                )
            })?,
            (Some(_), None) => {
                return Err(tonic::Status::unauthenticated(
                    "the bearer token is not a JWT, and this deployment accepts only JWTs from its identity provider"
                        .to_string(),
                ));
            }
            (None, None) => return Ok(None),
        };
        if !identity.allows(scope) {
            return Err(tonic::Status::permission_denied(format!(
                "identity {} lacks the `{scope}` scope that {path} needs (it has: {})",
                identity.name,
                identity.scopes.iter().map(|s| s.name()).collect::<Vec<_>>().join(", ")
            )));
        }
        Ok(Some(identity))
    }
}

/// The credentials a server with `args` accepts (`None`: no authentication configured): the
/// token file and the JWT keys, re-read when their files change; with `--auth-jwks-url`, the
/// provider's key set is fetched first (an error if that fails: the server could verify no
/// token) and kept fresh until a future made by `stop` resolves.
pub async fn server_credentials<S, F>(
    args: &crate::ServerArgs,
    stop: S,
) -> Result<Option<Reloadable<Credentials>>, String>
where
    S: Fn() -> F,
    F: std::future::Future<Output = ()> + Send + 'static,
{
    let keys = match (&args.auth_jwt_key, args.jwks_config()) {
        (Some(_), Some(_)) => {
            return Err("--auth-jwt-key and --auth-jwks-url both give the JWT keys: give one of them".into());
        }
        (Some(pem), None) => Some(crate::jwt::JwtKeys::Pem(pem.clone())),
        (None, Some(jwks)) => {
            let keys = crate::jwks::JwksKeys::start(jwks, stop()).await.map_err(|e| {
                format!("--auth-jwks-url: the identity provider's key set is needed to verify any token: {e}")
            })?;
            Some(crate::jwt::JwtKeys::Jwks(keys))
        }
        (None, None) => {
            if args.auth_jwt_issuer.is_some() || args.auth_jwt_audience.is_some() {
                return Err("--auth-jwt-issuer and --auth-jwt-audience need the JWT keys: --auth-jwt-key or \
                            --auth-jwks-url"
                    .into());
            }
            None
        }
    };
    let jwt = keys.map(|keys| crate::jwt::JwtConfig {
        keys,
        issuer: args.auth_jwt_issuer.clone(),
        audience: args.auth_jwt_audience.clone(),
    });
    let mut files: Vec<std::path::PathBuf> = args.auth_tokens.iter().cloned().collect();
    files.extend(jwt.as_ref().and_then(|j| j.keys.file()).map(Path::to_path_buf));
    if files.is_empty() && jwt.is_none() {
        return Ok(None);
    }
    let token_file = args.auth_tokens.clone();
    let build = move || Credentials::load(token_file.as_deref(), jwt.as_ref());
    let creds = if files.is_empty() {
        Reloadable::fixed(build()?)
    } else {
        Reloadable::watch("credentials", files, args.reload_interval(), build, stop())?
    };
    Ok(Some(creds))
}

impl Tokens {
    /// Decides a call with this token file alone (see [`Credentials::authorize`]).
    pub fn authorize(&self, path: &str, header: Option<&str>) -> Result<Option<Identity>, tonic::Status> {
        Credentials { tokens: Some(self.clone()), jwt: None }.authorize(path, header)
    }
}

/// The tower layer: every request through [`Credentials::authorize`] (or through untouched
/// without credentials).
#[derive(Debug, Clone, Default)]
pub struct AuthLayer {
    tokens: Option<Reloadable<Credentials>>,
}

impl AuthLayer {
    /// Checks requests against the credentials in force; `None` lets every request through.
    pub fn new(tokens: Option<Reloadable<Credentials>>) -> Self {
        Self { tokens }
    }

    /// Checks requests against a fixed token file.
    pub fn with_tokens(tokens: Tokens) -> Self {
        Self::new(Some(Reloadable::fixed(Credentials { tokens: Some(tokens), jwt: None })))
    }
}

impl<S> tower::Layer<S> for AuthLayer {
    type Service = Auth<S>;

    fn layer(&self, inner: S) -> Self::Service {
        Auth { inner, tokens: self.tokens.clone() }
    }
}

/// The service [`AuthLayer`] makes.
#[derive(Debug, Clone)]
pub struct Auth<S> {
    inner: S,
    tokens: Option<Reloadable<Credentials>>,
}

impl<S, B> tower::Service<http::Request<B>> for Auth<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = std::pin::Pin<Box<dyn std::future::Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<B>) -> Self::Future {
        if let Some(tokens) = &self.tokens {
            let header = request.headers().get(http::header::AUTHORIZATION).and_then(|v| v.to_str().ok());
            match tokens.get().authorize(request.uri().path(), header) {
                Ok(Some(identity)) => {
                    request.extensions_mut().insert(identity);
                }
                Ok(None) => {}
                Err(status) => {
                    tracing::info!(path = request.uri().path(), code = ?status.code(), "call refused");
                    return Box::pin(std::future::ready(Ok(status.into_http())));
                }
            }
        }
        Box::pin(self.inner.call(request))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn tokens() -> Tokens {
        Tokens::parse(&format!(
            "# ward screens\nward-3 stream,read {}\ntrainer-ci train,read {}  # CI\nops admin {}\n",
            token_hash_line("t-ward"),
            token_hash_line("t-train"),
            token_hash_line("t-ops")
        ))
        .unwrap()
    }

    #[test]
    fn scopes_follow_the_methods() {
        assert_eq!(required_scope("/grpc.health.v1.Health/Check"), None);
        assert_eq!(required_scope("/capsule.v1.Fusion/Localize"), Some(Scope::Stream));
        assert_eq!(required_scope("/capsule.v1.Fusion/GetInfo"), Some(Scope::Read));
        assert_eq!(required_scope("/capsule.v1.Fusion/ReloadModels"), Some(Scope::Admin));
        assert_eq!(required_scope("/capsule.v1.Trainer/Train"), Some(Scope::Train));
        assert_eq!(required_scope("/capsule.v1.Trainer/GetModel"), Some(Scope::Read));
        assert_eq!(required_scope("/capsule.v1.MagneticLocalizer/Locate"), Some(Scope::Stream));
        assert_eq!(required_scope("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"), Some(Scope::Read));
        assert_eq!(required_scope("/capsule.v1.Unknown/X"), Some(Scope::Admin));
        assert_eq!(required_scope("garbage"), Some(Scope::Admin));
    }

    #[test]
    fn calls_are_authenticated_then_authorized() {
        let t = tokens();
        let ok = t.authorize("/capsule.v1.Fusion/Localize", Some("Bearer t-ward")).unwrap().unwrap();
        assert_eq!(ok.name, "ward-3");
        assert!(t.authorize("/grpc.health.v1.Health/Check", None).unwrap().is_none(), "health stays open");
        let e = t.authorize("/capsule.v1.Fusion/Localize", None).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        assert!(e.message().contains("authorization: Bearer"), "{}", e.message());
        let e = t.authorize("/capsule.v1.Fusion/Localize", Some("Bearer nope")).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        let e = t.authorize("/capsule.v1.Fusion/Localize", Some("Basic dXNlcg==")).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        let e = t.authorize("/capsule.v1.Trainer/Train", Some("Bearer t-ward")).unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
        assert!(e.message().contains("`train` scope") && e.message().contains("ward-3"), "{}", e.message());
        assert!(t.authorize("/capsule.v1.Trainer/Train", Some("Bearer t-train")).is_ok());
        assert!(t.authorize("/capsule.v1.Fusion/Localize", Some("Bearer t-train")).is_err());
        // admin may do everything, including calls no scope names.
        assert!(t.authorize("/capsule.v1.Fusion/Localize", Some("Bearer t-ops")).is_ok());
        assert!(t.authorize("/capsule.v1.Other/Call", Some("Bearer t-ops")).is_ok());
        assert!(t.authorize("/capsule.v1.Other/Call", Some("Bearer t-ward")).is_err());
    }

    #[test]
    fn bad_token_files_are_refused_with_the_line() {
        for (text, says) in [
            ("", "no token"),
            ("a stream", "line 1: expected"),
            ("a fly sha256:00", "unknown scope \"fly\""),
            ("a stream sha256:00", "64 hex digits"),
            ("a stream 1234", "64 hex digits"),
            (format!("a stream sha256:{}", "+a".repeat(32)).as_str(), "64 hex digits"),
            ("bad/name stream sha256:0000000000000000000000000000000000000000000000000000000000000000", "identity"),
        ] {
            let e = Tokens::parse(text).unwrap_err();
            assert!(e.contains(says), "{text:?}: {e}");
        }
        let line = format!("a stream {}", token_hash_line("x"));
        let e = Tokens::parse(&format!("{line}\n{line}\n")).unwrap_err();
        assert!(e.contains("line 2") && e.contains("twice"), "{e}");
        // The token itself never appears in the parsed form's debug output.
        let t = Tokens::parse(&line).unwrap();
        assert!(!format!("{t:?}").contains("sha256"));
    }
}
