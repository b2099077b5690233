//! `Accept` header negotiation: which representation of a result the client wants.

/// How results go back to the client.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Representation {
    /// The derained frame as PNG (one frame) or `multipart/mixed` of PNG parts (several).
    Png,
    /// The same with JPEG.
    Jpeg,
    /// JSON (one frame) or NDJSON (several): angles, timings and the image in base64.
    Json,
}

/// What the server can produce, in its order of preference when the client does not care.
const OFFERS: &[(&str, Representation)] = &[
    ("image/png", Representation::Png),
    ("multipart/mixed", Representation::Png),
    ("image/jpeg", Representation::Jpeg),
    ("application/json", Representation::Json),
    ("application/x-ndjson", Representation::Json),
];

/// Picks the offered representation with the highest `q` in `accept`, ties going to the server's
/// order; `None` when the client accepts none of them. No header means "anything".
pub fn negotiate(accept: Option<&str>) -> Option<Representation> {
    let Some(accept) = accept.map(str::trim).filter(|value| !value.is_empty()) else {
        return Some(OFFERS[0].1);
    };
    let ranges: Vec<(String, f32)> = accept.split(',').filter_map(parse_range).collect();
    let mut best: Option<(f32, Representation)> = None;
    for &(offer, representation) in OFFERS {
        let quality = ranges
            .iter()
            .filter(|(range, _)| matches(range, offer))
            // The most specific matching range decides (RFC 9110 §12.5.1).
            .max_by_key(|(range, _)| specificity(range))
            .map_or(0.0, |&(_, q)| q);
        if quality > 0.0 && best.is_none_or(|(best_q, _)| quality > best_q) {
            best = Some((quality, representation));
        }
    }
    best.map(|(_, representation)| representation)
}

/// `type/subtype;q=0.5;other=x` → (`type/subtype` lower-cased, 0.5). Malformed q counts as 1.
fn parse_range(item: &str) -> Option<(String, f32)> {
    let mut parts = item.split(';');
    let range = parts.next()?.trim().to_ascii_lowercase();
    if !range.contains('/') {
        return None;
    }
    let quality = parts
        .filter_map(|param| param.split_once('='))
        .find(|(name, _)| name.trim().eq_ignore_ascii_case("q"))
        .and_then(|(_, value)| value.trim().parse::<f32>().ok())
        .map_or(1.0, |q| q.clamp(0.0, 1.0));
    Some((range, quality))
}

fn matches(range: &str, offer: &str) -> bool {
    if range == "*/*" || range == offer {
        return true;
    }
    match (range.split_once('/'), offer.split_once('/')) {
        (Some((range_type, "*")), Some((offer_type, _))) => range_type == offer_type,
        _ => false,
    }
}

fn specificity(range: &str) -> u8 {
    if range == "*/*" {
        0
    } else if range.ends_with("/*") {
        1
    } else {
        2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_header_or_wildcard_gives_png() {
        assert_eq!(negotiate(None), Some(Representation::Png));
        assert_eq!(negotiate(Some("")), Some(Representation::Png));
        assert_eq!(negotiate(Some("*/*")), Some(Representation::Png));
        assert_eq!(negotiate(Some("image/*")), Some(Representation::Png));
    }

    #[test]
    fn explicit_types_win() {
        assert_eq!(negotiate(Some("image/jpeg")), Some(Representation::Jpeg));
        assert_eq!(
            negotiate(Some("application/json")),
            Some(Representation::Json)
        );
        assert_eq!(
            negotiate(Some("application/x-ndjson")),
            Some(Representation::Json)
        );
        assert_eq!(
            negotiate(Some("multipart/mixed")),
            Some(Representation::Png)
        );
    }

    #[test]
    fn quality_values_rank_and_exclude() {
        assert_eq!(
            negotiate(Some("image/png;q=0.2, image/jpeg;q=0.9")),
            Some(Representation::Jpeg)
        );
        assert_eq!(
            negotiate(Some("image/*;q=0.1, application/json")),
            Some(Representation::Json)
        );
        // A more specific range overrides a wildcard, including a refusal.
        assert_eq!(
            negotiate(Some("*/*, image/png;q=0, multipart/mixed;q=0")),
            Some(Representation::Jpeg)
        );
    }

    #[test]
    fn nothing_acceptable_is_none() {
        assert_eq!(negotiate(Some("text/html")), None);
        assert_eq!(negotiate(Some("image/*;q=0, application/*;q=0")), None);
    }
}
