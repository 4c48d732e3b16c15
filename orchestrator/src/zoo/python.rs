//! The Python expressions rl-zoo writes in its YAML strings, as far as its entries use them.

use anyhow::bail;

#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Number(f64),
    Bool(bool),
    /// A dotted name such as `nn.ReLU`.
    Name(String),
    List(Vec<Value>),
    /// `name(key=value, …)`, e.g. `dict(...)`.
    Call(String, Vec<(String, Value)>),
}

impl Value {
    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            _ => None,
        }
    }
}

pub fn parse(text: &str) -> anyhow::Result<Value> {
    let mut p = Parser {
        s: text.as_bytes(),
        at: 0,
        text,
    };
    let v = p.value()?;
    p.blank();
    if p.at != p.s.len() {
        bail!("{text:?}: unexpected {:?} at {}", &text[p.at..], p.at);
    }
    Ok(v)
}

struct Parser<'a> {
    s: &'a [u8],
    at: usize,
    text: &'a str,
}

impl Parser<'_> {
    fn blank(&mut self) {
        while self.at < self.s.len() && self.s[self.at].is_ascii_whitespace() {
            self.at += 1;
        }
    }

    fn eat(&mut self, c: u8) -> bool {
        self.blank();
        if self.s.get(self.at) == Some(&c) {
            self.at += 1;
            true
        } else {
            false
        }
    }

    fn fail<T>(&self, what: &str) -> anyhow::Result<T> {
        bail!("{:?}: expected {what} at {}", self.text, self.at)
    }

    fn word(&mut self) -> String {
        self.blank();
        let start = self.at;
        while self.at < self.s.len()
            && (self.s[self.at].is_ascii_alphanumeric() || b"_.".contains(&self.s[self.at]))
        {
            self.at += 1;
        }
        self.text[start..self.at].to_string()
    }

    /// `item`s separated by commas (a trailing one allowed) up to and including `close`.
    fn items<T>(
        &mut self,
        close: u8,
        mut item: impl FnMut(&mut Self) -> anyhow::Result<T>,
    ) -> anyhow::Result<Vec<T>> {
        let mut out = Vec::new();
        loop {
            if self.eat(close) {
                return Ok(out);
            }
            out.push(item(self)?);
            if self.eat(b',') {
                continue;
            }
            if self.eat(close) {
                return Ok(out);
            }
            return self.fail(&format!("',' or '{}'", close as char));
        }
    }

    fn value(&mut self) -> anyhow::Result<Value> {
        self.blank();
        match self.s.get(self.at) {
            Some(b'[') => {
                self.at += 1;
                Ok(Value::List(self.items(b']', Self::value)?))
            }
            Some(c) if c.is_ascii_digit() || *c == b'-' || *c == b'+' || *c == b'.' => {
                let start = self.at;
                self.at += 1;
                while self.at < self.s.len()
                    && (self.s[self.at].is_ascii_alphanumeric()
                        || b".+-".contains(&self.s[self.at]))
                {
                    self.at += 1;
                }
                match self.text[start..self.at].parse() {
                    Ok(x) => Ok(Value::Number(x)),
                    Err(_) => self.fail("a number"),
                }
            }
            Some(c) if c.is_ascii_alphabetic() || *c == b'_' => {
                let name = self.word();
                match name.as_str() {
                    "True" => return Ok(Value::Bool(true)),
                    "False" => return Ok(Value::Bool(false)),
                    _ => {}
                }
                if !self.eat(b'(') {
                    return Ok(Value::Name(name));
                }
                let args = self.items(b')', |p| {
                    let key = p.word();
                    if key.is_empty() || !p.eat(b'=') {
                        return p.fail("key=value");
                    }
                    Ok((key, p.value()?))
                })?;
                Ok(Value::Call(name, args))
            }
            _ => self.fail("a value"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_zoo_policy_kwargs_parse() {
        let v = parse(
            "dict(\n  log_std_init=-2,\n  ortho_init=False,\n  activation_fn=nn.ReLU,\n  \
             net_arch=dict(pi=[256, 256], vf=[256, 256])\n )",
        )
        .unwrap();
        let Value::Call(name, args) = v else {
            panic!("{v:?}")
        };
        assert_eq!(name, "dict");
        assert_eq!(args[0], ("log_std_init".into(), Value::Number(-2.0)));
        assert_eq!(args[1], ("ortho_init".into(), Value::Bool(false)));
        assert_eq!(
            args[2],
            ("activation_fn".into(), Value::Name("nn.ReLU".into()))
        );
        let pi = Value::List(vec![Value::Number(256.0), Value::Number(256.0)]);
        assert_eq!(
            args[3],
            (
                "net_arch".into(),
                Value::Call(
                    "dict".into(),
                    vec![("pi".into(), pi.clone()), ("vf".into(), pi)]
                )
            )
        );
        // Trailing commas, as some entries write them.
        assert!(parse("dict(a=[1, 2,], b=1e-3,)").is_ok());
        assert!(parse("dict(a=[1, 2)").is_err());
        assert!(parse("dict(a=1) extra").is_err());
    }
}
