//! Command-line value parsers: comma-separated finite vectors. (Configuration files are
//! read by `p2m_sim::config`.)

/// Parses `a,b,c` (exactly `N` finite numbers).
pub fn finite_vec<const N: usize>(s: &str) -> Result<[f32; N], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != N {
        return Err(format!("expected {N} comma-separated numbers, got {} in '{s}'", parts.len()));
    }
    let mut out = [0.0f32; N];
    for (o, p) in out.iter_mut().zip(&parts) {
        let v: f32 = p.parse().map_err(|_| format!("'{p}' is not a number"))?;
        if !v.is_finite() {
            return Err(format!("'{p}' is not a finite number"));
        }
        *o = v;
    }
    Ok(out)
}

/// `x,y,z`.
pub fn vec3(s: &str) -> Result<[f32; 3], String> {
    finite_vec::<3>(s)
}

/// `w,x,y,z`, a rotation quaternion (norm within [0.9, 1.1]; normalised by the core).
pub fn quat(s: &str) -> Result<[f32; 4], String> {
    let q = finite_vec::<4>(s)?;
    let n2: f32 = q.iter().map(|v| v * v).sum();
    if !(0.81..=1.21).contains(&n2) {
        return Err(format!("'{s}' is not a unit quaternion (norm {:.3})", n2.sqrt()));
    }
    Ok(q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_refuses() {
        assert_eq!(vec3("1, 2,3"), Ok([1.0, 2.0, 3.0]));
        assert!(vec3("1,2").unwrap_err().contains("expected 3"));
        assert!(vec3("1,nan,2").unwrap_err().contains("not a finite number"));
        assert!(vec3("1,inf,2").is_err());
        assert!(vec3("1,a,2").unwrap_err().contains("not a number"));
        assert!(quat("0,0,0,0").unwrap_err().contains("not a unit quaternion"));
        assert_eq!(quat("1,0,0,0"), Ok([1.0, 0.0, 0.0, 0.0]));
    }
}
