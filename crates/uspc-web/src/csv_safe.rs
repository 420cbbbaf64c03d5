//! Spreadsheet-safe text cells for every CSV uspc writes (the dashboard's exports and
//! `uspc report`'s results.csv), by OWASP's CSV-injection rule: worker ids, run names and
//! metric keys come from clients, and a cell like `=HYPERLINK(...)` would run as a formula
//! in Excel, LibreOffice or Sheets.

use std::borrow::Cow;

/// First characters that make a spreadsheet read a cell as a formula: OWASP's `=`, `+`, `-`,
/// `@`, tab and carriage return, plus the full-width `＝＋－＠` some Excel locales accept too.
const FORMULA_STARTS: [char; 10] = ['=', '+', '-', '@', '\t', '\r', '＝', '＋', '－', '＠'];

/// A text cell with a leading `'` when it would start a formula (the writer then quotes it as
/// needed). Only for text: numbers we format ourselves (`-0.5`) must stay numbers.
pub fn text_cell(s: &str) -> Cow<'_, str> {
    if s.starts_with(FORMULA_STARTS) {
        Cow::Owned(format!("'{s}"))
    } else {
        Cow::Borrowed(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formula_starts_get_a_quote_and_the_rest_is_unchanged() {
        let cases = [
            ("=1+1", "'=1+1"),
            ("+1", "'+1"),
            ("-1", "'-1"),
            ("@SUM(A1)", "'@SUM(A1)"),
            ("\tx", "'\tx"),
            ("\rx", "'\rx"),
            ("＝1", "'＝1"),
            ("worker-0", "worker-0"),
            ("a=b", "a=b"),
            (" =x", " =x"),
            ("", ""),
        ];
        let failures: Vec<String> = cases
            .iter()
            .filter(|(input, want)| text_cell(input) != *want)
            .map(|(input, want)| format!("{input:?}: want {want:?}, got {:?}", text_cell(input)))
            .collect();
        assert!(failures.is_empty(), "{failures:#?}");
    }
}
