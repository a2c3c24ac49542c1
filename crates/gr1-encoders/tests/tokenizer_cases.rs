//! The ids OpenAI's `clip.tokenize` gave for the recorded instructions
//! (`tests/fixtures/gr1-tiny/tokenizer_cases.json`).

use gr1_encoders::ClipTokenizer;

#[test]
fn recorded_cases_give_exactly_the_openai_ids() {
    let path = gr1_testkit::tiny("tokenizer_cases.json");
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let tok = ClipTokenizer::embedded();
    let mut n = 0;
    for case in cases["cases"]
        .as_array()
        .unwrap()
        .iter()
        .chain(cases["extra_cases"].as_array().unwrap())
    {
        let text = case["text"].as_str().unwrap();
        let want: Vec<u32> = case["ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        assert_eq!(tok.encode(text, false).unwrap(), want, "{text:?}");
        n += 1;
    }
    assert_eq!(n, 6);
}
