//! Who may call: a shared token, checked on every Agent call when one is configured.
//! The token comes from a file or the environment, never the command line (where
//! `ps` would show it). Clients send it as `authorization: Bearer <token>`.
use std::path::Path;

use anyhow::{bail, Context, Result};
use tonic::{Request, Status};

pub const TOKEN_ENV: &str = "RESWM_TOKEN";

/// The token from `file`, else from `$RESWM_TOKEN`; `None` if neither is set.
pub fn load_token(file: Option<&Path>) -> Result<Option<String>> {
    let token = match file {
        Some(path) => Some(
            std::fs::read_to_string(path)
                .with_context(|| format!("reading the token file {}", path.display()))?
                .trim()
                .to_string(),
        ),
        None => std::env::var(TOKEN_ENV).ok().map(|t| t.trim().to_string()),
    };
    match token {
        Some(t) if t.is_empty() => bail!("the token is empty"),
        Some(t) if t.len() < 16 => bail!("the token must have at least 16 characters, got {}", t.len()),
        other => Ok(other),
    }
}

/// A tonic interceptor: UNAUTHENTICATED unless the call carries the token.
#[derive(Clone)]
pub struct CheckToken(Option<String>);

impl CheckToken {
    pub fn new(token: Option<String>) -> Self {
        CheckToken(token)
    }
}

impl tonic::service::Interceptor for CheckToken {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(want) = &self.0 else { return Ok(request) };
        let got = request.metadata().get("authorization").and_then(|v| v.to_str().ok());
        match got.and_then(|v| v.strip_prefix("Bearer ")) {
            Some(token) if constant_time_eq(token.as_bytes(), want.as_bytes()) => Ok(request),
            Some(_) => Err(Status::unauthenticated("wrong token")),
            None => Err(Status::unauthenticated(
                "this server needs a token: send metadata `authorization: Bearer <token>` \
                 (the Python client reads $RESWM_TOKEN)",
            )),
        }
    }
}

/// Compares without returning early, so timing does not reveal a matching prefix.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    fn call(check: &mut CheckToken, header: Option<&str>) -> Result<(), tonic::Code> {
        let mut req = Request::new(());
        if let Some(h) = header {
            req.metadata_mut().insert("authorization", h.parse().unwrap());
        }
        check.call(req).map(|_| ()).map_err(|s| s.code())
    }

    #[test]
    fn only_the_right_token_passes() {
        let mut check = CheckToken::new(Some("0123456789abcdef".into()));
        assert_eq!(call(&mut check, Some("Bearer 0123456789abcdef")), Ok(()));
        assert_eq!(call(&mut check, Some("Bearer 0123456789abcdeX")), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut check, Some("Bearer 0123456789abcde")), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut check, Some("0123456789abcdef")), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut check, None), Err(tonic::Code::Unauthenticated));
        let mut open = CheckToken::new(None);
        assert_eq!(call(&mut open, None), Ok(()));
    }
}
