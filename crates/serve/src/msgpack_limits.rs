//! A request's msgpack structure checked on its raw bytes before anything is decoded: at most
//! `MAX_ELEMENTS` values, nested at most `MAX_DEPTH` deep, every length inside the message. A
//! message of millions of nils (a few bytes each, 32 bytes each once decoded into `rmpv::Value`s)
//! is refused here, without the allocation; a well-formed request holds a few dozen values (a map
//! of three numpy arrays, each a map of four entries with one binary blob).

/// Most msgpack values (of any kind, containers included) in one request.
pub const MAX_ELEMENTS: usize = 4096;
/// Deepest nesting of arrays and maps.
pub const MAX_DEPTH: usize = 16;

/// `Ok` when `bytes` is exactly one msgpack value within the limits; else why not.
pub fn check_structure(bytes: &[u8]) -> Result<(), String> {
    let mut pos = 0usize;
    // Values still to read at each open level; the message itself is one value.
    let mut pending: Vec<u64> = vec![1];
    let mut elements = 0usize;
    while let Some(top) = pending.last_mut() {
        if *top == 0 {
            pending.pop();
            continue;
        }
        *top -= 1;
        elements += 1;
        if elements > MAX_ELEMENTS {
            return Err(format!("more than {MAX_ELEMENTS} msgpack values (a request holds a few dozen)"));
        }
        let (skip, children) = header(bytes, &mut pos)?;
        pos = pos.checked_add(skip).filter(|&p| p <= bytes.len()).ok_or("a length runs past the message's end")?;
        if children > 0 {
            // Every value takes at least one byte: a count beyond the bytes left is a lie.
            if children > (bytes.len() - pos) as u64 {
                return Err(format!("a container declares {children} values, more than the message's bytes"));
            }
            if pending.len() > MAX_DEPTH {
                return Err(format!("nested deeper than {MAX_DEPTH} levels"));
            }
            pending.push(children);
        }
    }
    if pos != bytes.len() {
        return Err(format!("{} bytes after the request's value", bytes.len() - pos));
    }
    Ok(())
}

/// Reads the value header at `pos` (advancing past it): the payload bytes to skip and the number
/// of child values that follow.
fn header(bytes: &[u8], pos: &mut usize) -> Result<(usize, u64), String> {
    let marker = *bytes.get(*pos).ok_or("the message ends inside a value")?;
    *pos += 1;
    let mut int = |n: usize| -> Result<u64, String> {
        let b = bytes.get(*pos..*pos + n).ok_or("the message ends inside a length")?;
        *pos += n;
        Ok(b.iter().fold(0u64, |acc, &x| acc << 8 | x as u64))
    };
    let len = |v: u64| usize::try_from(v).map_err(|_| "a length beyond this machine's memory".to_string());
    Ok(match marker {
        0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, 0),
        0x80..=0x8f => (0, 2 * (marker & 0x0f) as u64),
        0x90..=0x9f => (0, (marker & 0x0f) as u64),
        0xa0..=0xbf => ((marker & 0x1f) as usize, 0),
        0xc4 | 0xd9 => (len(int(1)?)?, 0),
        0xc5 | 0xda => (len(int(2)?)?, 0),
        0xc6 | 0xdb => (len(int(4)?)?, 0),
        0xc7 => (len(int(1)?)? + 1, 0),
        0xc8 => (len(int(2)?)? + 1, 0),
        0xc9 => (len(int(4)?)?.checked_add(1).ok_or("an ext length beyond memory")?, 0),
        0xca => (4, 0),
        0xcb => (8, 0),
        0xcc | 0xd0 => (1, 0),
        0xcd | 0xd1 => (2, 0),
        0xce | 0xd2 => (4, 0),
        0xcf | 0xd3 => (8, 0),
        0xd4 => (2, 0),
        0xd5 => (3, 0),
        0xd6 => (5, 0),
        0xd7 => (9, 0),
        0xd8 => (17, 0),
        0xdc => (0, int(2)?),
        0xdd => (0, int(4)?),
        0xde => (0, 2 * int(2)?),
        0xdf => (0, 2 * int(4)?),
        0xc1 => return Err("byte 0xc1 is not msgpack".into()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rmpv::Value;

    fn bytes(v: &Value) -> Vec<u8> {
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, v).unwrap();
        out
    }

    #[test]
    fn well_formed_values_pass_and_abuse_is_refused_before_decoding() {
        let good = Value::Map(vec![
            (Value::from("a"), Value::Binary(vec![7; 70_000])),
            (Value::from("b"), Value::Array(vec![Value::from(1u64 << 40), Value::from(-3), Value::F32(1.5)])),
            (Value::from("c"), Value::from("x".repeat(300))),
            (Value::from("d"), Value::Ext(1, vec![0; 3])),
        ]);
        assert_eq!(check_structure(&bytes(&good)), Ok(()));
        // A million nils: refused by count.
        let nils = bytes(&Value::Array(vec![Value::Nil; 1_000_000]));
        assert!(check_structure(&nils).unwrap_err().contains("msgpack values"));
        // A header claiming 4 billion values in a few bytes.
        assert!(check_structure(&[0xdd, 0xff, 0xff, 0xff, 0xff, 0xc0]).unwrap_err().contains("more than the message"));
        // Deep nesting.
        let mut deep = Value::Nil;
        for _ in 0..40 {
            deep = Value::Array(vec![deep]);
        }
        assert!(check_structure(&bytes(&deep)).unwrap_err().contains("deeper"));
        // Truncation, a length past the end, trailing bytes, the unused marker.
        let full = bytes(&good);
        assert!(check_structure(&full[..full.len() - 1]).is_err());
        assert!(check_structure(&[0xc6, 0x7f, 0xff, 0xff, 0xff, 1, 2]).unwrap_err().contains("past the message"));
        assert!(check_structure(&[0xc0, 0xc0]).unwrap_err().contains("after the request"));
        assert!(check_structure(&[0xc1]).is_err());
        assert!(check_structure(&[]).is_err());
    }
}
