//! Tokens of the expression language.
//!
//! Only ASCII is accepted, and the first non-ASCII character is reported as
//! an error, so every position the lexer hands out is both a byte offset and
//! a character index: callers never need to translate between the two.

use super::ExprError;

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Tok {
    /// `exact` records whether the decimal literal equals its `f64` exactly;
    /// interval mode widens inexact literals so the enclosure holds the
    /// number the user wrote, not its binary approximation.
    Num {
        value: f64,
        exact: bool,
    },
    Ident,
    Plus,
    Minus,
    Star,
    Slash,
    Caret,
    LParen,
    RParen,
    Comma,
    End,
}

#[derive(Clone, Copy, Debug)]
pub(super) struct Token {
    pub kind: Tok,
    pub start: usize,
    pub end: usize,
}

/// One-token-lookahead lexer. Lexing lazily keeps errors in source order: a
/// bad character late in the text does not mask an earlier syntax error.
pub(super) struct Lexer<'s> {
    src: &'s str,
    pos: usize,
    peeked: Option<Token>,
    expression: usize,
}

impl<'s> Lexer<'s> {
    pub fn new(src: &'s str, expression: usize) -> Self {
        Lexer {
            src,
            pos: 0,
            peeked: None,
            expression,
        }
    }

    pub fn text(&self, t: &Token) -> &'s str {
        &self.src[t.start..t.end]
    }

    /// The token as it should appear after "found" in a message.
    pub fn describe(&self, t: &Token) -> String {
        match t.kind {
            Tok::End => "end of input".to_string(),
            _ => format!("'{}'", self.text(t)),
        }
    }

    pub fn error(&self, position: usize, message: String) -> ExprError {
        ExprError {
            expression: self.expression,
            position,
            message,
        }
    }

    pub fn peek(&mut self) -> Result<Token, ExprError> {
        match self.peeked {
            Some(t) => Ok(t),
            None => {
                let t = self.scan()?;
                self.peeked = Some(t);
                Ok(t)
            }
        }
    }

    pub fn next(&mut self) -> Result<Token, ExprError> {
        let t = self.peek()?;
        self.peeked = None;
        Ok(t)
    }

    fn scan(&mut self) -> Result<Token, ExprError> {
        let bytes = self.src.as_bytes();
        while self.pos < bytes.len() && matches!(bytes[self.pos], b' ' | b'\t' | b'\n' | b'\r') {
            self.pos += 1;
        }
        let start = self.pos;
        let Some(&c) = bytes.get(start) else {
            return Ok(Token {
                kind: Tok::End,
                start,
                end: start,
            });
        };
        let single = |kind| Token {
            kind,
            start,
            end: start + 1,
        };
        let token = match c {
            b'+' => single(Tok::Plus),
            b'-' => single(Tok::Minus),
            b'*' => single(Tok::Star),
            b'/' => single(Tok::Slash),
            b'^' => single(Tok::Caret),
            b'(' => single(Tok::LParen),
            b')' => single(Tok::RParen),
            b',' => single(Tok::Comma),
            b'0'..=b'9' | b'.' => self.number(start)?,
            c if c.is_ascii_alphabetic() || c == b'_' => {
                let end = start
                    + bytes[start..]
                        .iter()
                        .take_while(|b| b.is_ascii_alphanumeric() || **b == b'_')
                        .count();
                Token {
                    kind: Tok::Ident,
                    start,
                    end,
                }
            }
            _ => {
                // `start` is a char boundary: everything before it is ASCII.
                let ch = self.src[start..].chars().next().unwrap_or('?');
                return Err(self.error(start, format!("unexpected character {ch:?}")));
            }
        };
        self.pos = token.end;
        Ok(token)
    }

    /// `digits [. digits] [e [+-] digits]` or `. digits ...`. Anything
    /// alphanumeric glued to the end (`2x`, `1.2.3`, `1e`) makes the whole
    /// run a malformed number, which is a clearer message than the
    /// "expected an operator" that splitting it would produce.
    fn number(&self, start: usize) -> Result<Token, ExprError> {
        let b = self.src.as_bytes();
        let digits = |i: usize| i + b[i..].iter().take_while(|c| c.is_ascii_digit()).count();
        let mut end = digits(start);
        let mut mantissa_digits = end - start;
        if b.get(end) == Some(&b'.') {
            let after = digits(end + 1);
            mantissa_digits += after - end - 1;
            end = after;
        }
        if matches!(b.get(end), Some(b'e' | b'E')) {
            let mut i = end + 1;
            if matches!(b.get(i), Some(b'+' | b'-')) {
                i += 1;
            }
            if b.get(i).is_some_and(u8::is_ascii_digit) {
                end = digits(i);
            }
        }
        let glued = |c: &u8| c.is_ascii_alphanumeric() || *c == b'_' || *c == b'.';
        if mantissa_digits == 0 || b.get(end).is_some_and(glued) {
            let stop = end + b[end..].iter().take_while(|c| glued(c)).count();
            return Err(self.error(
                start,
                format!("malformed number '{}'", &self.src[start..stop]),
            ));
        }
        let text = &self.src[start..end];
        let value: f64 = text
            .parse()
            .map_err(|_| self.error(start, format!("malformed number '{text}'")))?;
        if !value.is_finite() {
            return Err(self.error(start, format!("number '{text}' is out of range")));
        }
        Ok(Token {
            kind: Tok::Num {
                value,
                exact: decimal_is_exact(text),
            },
            start,
            end,
        })
    }
}

/// Whether the decimal literal `text` (already validated by the lexer) is
/// exactly representable as an `f64`. Literals with more than 38 significant
/// digits are reported inexact without checking: that only costs an ulp of
/// width in interval mode, never soundness.
///
/// The literal is `M * 10^e` with `M` not divisible by 10. It is an `f64` iff
/// `M * 10^e = odd * 2^p` with `odd < 2^53` and `p >= -1074` (the lowest
/// subnormal bit); overflow cannot occur because the lexer rejects infinite
/// values first.
pub(super) fn decimal_is_exact(text: &str) -> bool {
    let (mantissa, exp10) = match text.find(['e', 'E']) {
        Some(i) => match text[i + 1..].parse::<i64>() {
            Ok(e) => (&text[..i], e),
            Err(_) => return false,
        },
        None => (text, 0),
    };
    let (int, frac) = mantissa.split_once('.').unwrap_or((mantissa, ""));
    let all: Vec<u8> = int.bytes().chain(frac.bytes()).collect();
    let mut e = exp10 - frac.len() as i64;
    let first = all.iter().position(|&c| c != b'0');
    let Some(first) = first else {
        return true; // zero
    };
    let mut digits = &all[first..];
    while let Some((&b'0', rest)) = digits.split_last() {
        digits = rest;
        e += 1;
    }
    if digits.len() > 38 {
        return false;
    }
    let mut m: u128 = digits
        .iter()
        .fold(0, |acc, &d| acc * 10 + u128::from(d - b'0'));
    // Divide out 5^-e for negative exponents; then M*10^e = m * 2^e.
    if e < 0 {
        for _ in 0..-e {
            if !m.is_multiple_of(5) {
                return false;
            }
            m /= 5;
        }
    } else {
        for _ in 0..e {
            match m.checked_mul(5) {
                Some(v) => m = v,
                None => return false,
            }
        }
    }
    let tz = i64::from(m.trailing_zeros());
    let odd = m >> tz;
    odd < (1u128 << 53) && tz + e >= -1074
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exactness_of_decimal_literals() {
        for s in [
            "0",
            "0.0",
            "000",
            "0.5",
            ".5",
            "2.5e-1",
            "1e3",
            "1e22",
            "123",
            "0.125",
            "9007199254740992",
        ] {
            assert!(decimal_is_exact(s), "{s}");
        }
        for s in [
            "0.1",
            "1e-3",
            "1e23",
            "9007199254740993",
            "123456789012345678",
            "1e-400",
            "3.14159",
            "1024e-10",                // 5^-10
            "4.9406564584124654e-324", // 17 digits of 2^-1074, which has 751
        ] {
            assert!(!decimal_is_exact(s), "{s}");
        }
        // A power of two written in full is exact even though it has many digits.
        assert!(decimal_is_exact("0.0000152587890625")); // 2^-16
        assert!(decimal_is_exact("1180591620717411303424")); // 2^70
    }

    #[test]
    fn number_forms() {
        let lex = |s: &str| {
            let mut l = Lexer::new(s, 0);
            l.next().map(|t| t.kind)
        };
        assert_eq!(
            lex("2.5e2").ok(),
            Some(Tok::Num {
                value: 250.0,
                exact: true
            })
        );
        assert_eq!(
            lex("1.").ok(),
            Some(Tok::Num {
                value: 1.0,
                exact: true
            })
        );
        for bad in ["1.2.3", "2x", "1e", "1e+", ".", "3_"] {
            let e = lex(bad).unwrap_err();
            assert_eq!(e.position, 0);
            assert!(
                e.message.starts_with("malformed number"),
                "{bad}: {}",
                e.message
            );
        }
    }
}
