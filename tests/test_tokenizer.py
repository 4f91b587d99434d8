"""cookstate.runtime.tokenizer against open_clip's own tokenizer (ViT-B-32's SimpleTokenizer).

The reference comparisons need open_clip (and, through it, ftfy and regex), which the dev/CI
environment has; the runtime module itself must not import any of them.
"""

from __future__ import annotations

import ast
import hashlib
import html
import random
import subprocess
import sys
import time
import unicodedata
from pathlib import Path

import numpy as np
import pytest

from cookstate.runtime import tokenizer as tk
from cookstate.runtime.tokenizer import ClipTokenizer, clean_text, vocab_sha256

# sha256 of OpenAI CLIP's bpe_simple_vocab_16e6.txt.gz
CLIP_VOCAB_SHA256 = "924691ac288e54409236115652ad4aa250f48203de50a9e4722a6ecd48d6804a"

COOKING_PROMPTS = [
    "Boiling water",
    "Not boiling water",
    "Boiling and bubbling water",
    "Not boiling liquid water",
    "Water that is boiling",
    "Water that is not boiling",
    "Water that is boiling and bubbling",
    "Water that is not boiling and liquid",
    "Melted butter",
    "Unmelted butter",
    "Melted liquid butter",
    "Unmelted solid butter",
    "Butter that has melted",
    "Butter that has not melted",
    "Butter that has melted and turned to liquid",
    "Butter that has not melted and remains solid",
    "Cooked egg",
    "Uncooked egg",
    "Cooked and whitened egg",
    "Uncooked and raw egg",
    "Egg that has been cooked",
    "Egg that has not been cooked",
    "Egg that has been cooked and turned white",
    "Egg that has not been cooked and is raw",
    "Sauteed onions",
    "Unsauteed onions",
    "Sauteed and candied onions",
    "Still raw and white onions",
    "Onions that have been sauteed",
    "Onions that have not been sauteed",
    "Onions that have been sauteed and candied",
    "Onions that have not been sauteed and are still raw",
]

LONG_SENTENCES = [
    " ".join(COOKING_PROMPTS),  # far beyond 77 tokens
    "a photo of " + "very " * 80 + "hot water",
    "Boiling, bubbling, steaming, simmering, roiling water; " * 8,
    "1 2 3 4 5 6 7 8 9 0 " * 10,
    "🔥" * 100,
    "supercalifragilisticexpialidocious " * 20,
    "日本語のテキストはとても長くなることがあります。" * 5,
    # exactly at the boundary: 75 body tokens (+ sot/eot = 77), 76 and 77 body tokens
    "a " * 75,
    "a " * 76,
    "a " * 77,
]

HAND_WRITTEN = [
    # punctuation
    "Hello, world!",
    "Wait... what?!",
    "(boiling) [water] {pot}",
    "a-b_c/d\\e|f",
    "#1 @home ~50% ^_^",
    "“boiling”",
    "‘simmering’",
    "„Wasser“",
    "«eau»",
    "— en–dash — em—dash",
    "it’s done",
    "…",
    "!!!???",
    "<b>bold</b>",
    "a < b > c",
    "x<y",
    "e-mail: chef@example.com",
    "https://example.com/recipe?id=3&x=4",
    # digits and numbers
    "100°C",
    "212 °F",
    "3.5kg",
    "½ cup",
    "¼ tsp",
    "²",
    "x²+y³",
    "Ⅻ",
    "ⅻ o'clock",
    "一二三",
    "〇",
    "٣٤٥",
    "१२३",
    "①②③",
    "1,000,000",
    "2024-05-01",
    "10:30am",
    "$4.99",
    "€5",
    "£3",
    "¥100",
    "50%",
    "10³",
    # accents, NFC/NFD
    "café",
    "crème brûlée",
    "Ångström",
    "cafe\u0301",
    "Cafe\u0301 Cre\u0300me",
    "A\u030angstro\u0308m",
    "naïve façade",
    "jalapeño",
    "smørrebrød",
    "İstanbul",
    "straße",
    "ẞ",
    "hors d'œuvre",
    "bœuf",
    "Æble",
    "ŉ",
    "Ĳssel",
    "ǅemal",
    "ǉubljana",
    # emoji
    "🍳 frying an egg",
    "👩‍🍳 chef",
    "👨‍👩‍👧‍👦",
    "👍🏽 👍🏿",
    "🇯🇵🇫🇷",
    "❤️",
    "🏴\U000e0067\U000e0062\U000e0077\U000e006c\U000e0073\U000e007f",
    "🔥🔥🔥 hot",
    "🫕🥘🍲",
    "😀😃😄",
    "☕️",
    "©®™",
    # other scripts
    "日本語",
    "中文",
    "한국어",
    "русский",
    "العربية",
    "हिन्दी",
    "ไทย",
    "Ελληνικά",
    "עברית",
    "Tiếng Việt",
    "ｶﾀｶﾅ",
    "ﾃﾞｰﾀ",
    "お湯が沸騰している",
    "沸腾的水",
    "끓는 물",
    "кипящая вода",
    "ماء مغلي",
    "उबलता पानी",
    "น้ำเดือด",
    "βραστό νερό",
    "ᾳ ῼ",
    "ΣΊΣΥΦΟΣ",
    # HTML entities
    "&amp;",
    "&lt;b&gt;",
    "&#39;",
    "&amp;amp;",
    "fish &amp; chips",
    "&quot;hot&quot;",
    "&ldquo;x&rdquo;",
    "&#8220;boiling&#8221;",
    "&#x27;s",
    "&EACUTE;cole",
    "&eacute;",
    "&nbsp;hot&nbsp;",
    "&copy; 2024",
    "&lt;start_of_text&gt;",
    "a &lt; b",
    "5 &gt; 3 < 4",
    "&ldquo;x&rdquo;\n<b>&ldquo;y&rdquo;</b>\n&ldquo;z&rdquo;",
    "&notanentity;",
    "&#59;",
    "&#xD800;",
    "AT&T",
    "&&&",
    "&amp",
    # curly quotes, ligatures, widths
    "ﬁsh",
    "ﬂour",
    "ﬀ ﬃ ﬄ ﬅ ﬆ",
    "ＢＯＩＬＩＮＧ",
    "ｂｏｉｌｉｎｇ　ｗａｔｅｒ",
    "１００℃",
    "Ｈｅｌｌｏ！",
    "ʼokina",
    "‛reversed‟",
    # whitespace
    "  extra   spaces  ",
    "tabs\tand\ttabs",
    "new\nlines\n",
    "crlf\r\nline",
    "cr\ronly",
    "\u2028sep\u2029",
    "non\u00a0breaking\u00a0space",
    "narrow\u202fnbsp",
    "zero\u200bwidth\u200bspace",
    "zwj\u200dzwnj\u200c",
    "\ufeffbom",
    "ideographic\u3000space",
    "",
    " ",
    "\t\n",
    "\u00a0",
    "\u200b",
    # contractions and apostrophes
    "it's",
    "don't",
    "WE'LL",
    "I'M",
    "you're",
    "they've",
    "she'd",
    "'sand",
    "'s",
    "''s",
    "x'",
    "'",
    "rock'n'roll",
    "it'ſ",
    "ſtraße",
    "Don'T",
    "it' s",
    "o'clock's",
    # special tokens written in the text
    "<start_of_text>",
    "<end_of_text>",
    "a<start_of_text>b",
    "<<start_of_text>",
    "<ſtart_of_text>",
    "<START_OF_TEXT>",
    "<end_of_text><end_of_text>",
    # control characters
    "bell\x07char",
    "null\x00byte",
    "del\x7fchar",
    "esc\x1b[31mred\x1b[0m",
    "vt\x0bff\x0c",
    "\x1c\x1d\x1e\x1f",
    "next\x85line",
    "c1 \x93quoted\x94",
    "c1 \x80 euro",
    "c1 \x81 unassigned",
    "lrm\u200emark",
    "rlo\u202etext",
    "\u206adeprecated",
    "obj\ufffcrepl",
    "\ufffd",
    "\u0345",
]

FRAGMENTS = [
    "boiling",
    "water",
    "Melted",
    "butter",
    "egg",
    "raw",
    "onions",
    "candied",
    "sauteed",
    "that has",
    "not",
    "been",
    "cooked",
    "!",
    "?",
    ",",
    ".",
    "...",
    "'s",
    "'ll",
    "don't",
    "100°C",
    "3.5kg",
    "½",
    "²",
    "Ⅻ",
    "一二三",
    "café",
    "cafe\u0301",
    "crème brûlée",
    "Ångström",
    "🍳",
    "👩‍🍳",
    "👍🏽",
    "🔥",
    "日本語",
    "中文",
    "한국어",
    "русский",
    "العربية",
    "हिन्दी",
    "ไทย",
    "Ελληνικά",
    "&amp;",
    "&lt;b&gt;",
    "&#39;",
    "&amp;amp;",
    "“quoted”",
    "ﬁsh",
    "ﬂour",
    "ＢＯＩＬＩＮＧ",
    "\u00a0",
    "\u200b",
    "\t",
    "\n",
    "\r\n",
    "  ",
    "<start_of_text>",
    "'sand",
    "WE'LL",
    "x²",
    "$4.99",
    "(",
    ")",
    "-",
    "_",
    "/",
    "\x07",
    "12",
    "0",
    "Tiếng",
    "ｶﾀｶﾅ",
    "&ldquo;",
    "<",
    ">",
    "#",
]
SEPARATORS = [" ", " ", " ", "", "\t", "\n", ", ", "  "]


def _generated_corpus(count: int = 300, seed: int = 20240501) -> list[str]:
    rng = random.Random(seed)
    out = []
    for _ in range(count):
        parts = [rng.choice(FRAGMENTS) for _ in range(rng.randint(1, 9))]
        text = parts[0]
        for part in parts[1:]:
            text += rng.choice(SEPARATORS) + part
        if rng.random() < 0.3:
            text = text.upper() if rng.random() < 0.5 else text.title()
        out.append(text)
    return out


CORPUS = COOKING_PROMPTS + LONG_SENTENCES + HAND_WRITTEN + _generated_corpus()


@pytest.fixture(scope="module")
def ours() -> ClipTokenizer:
    return ClipTokenizer()


@pytest.fixture(scope="module")
def open_clip():
    import open_clip  # the reference implementation; installed with the dev extras

    return open_clip


@pytest.fixture(scope="module")
def ref(open_clip):
    return open_clip.get_tokenizer("ViT-B-32")


def _ref_array(ref, texts, context_length=77) -> np.ndarray:
    return ref(texts, context_length=context_length).numpy().astype(np.int64)


def _show_mismatches(ours, ref, texts, context_length=77) -> list[str]:
    a = ours(texts, context_length=context_length)
    b = _ref_array(ref, texts, context_length)
    return [
        f"{t!r}: ours={a[i][:12].tolist()} ref={b[i][:12].tolist()}"
        for i, t in enumerate(texts)
        if not np.array_equal(a[i], b[i])
    ]


# --------------------------------------------------------------------------------------
# Token ids equal open_clip's
# --------------------------------------------------------------------------------------


def test_corpus_is_a_few_hundred_sentences():
    assert len(CORPUS) >= 400
    assert len(set(CORPUS)) >= 350


def test_cooking_prompts_match_open_clip(ours, ref):
    a = ours(COOKING_PROMPTS)
    b = _ref_array(ref, COOKING_PROMPTS)
    assert a.shape == b.shape == (32, 77)
    assert a.dtype == np.int64
    np.testing.assert_array_equal(a, b)


def test_whole_corpus_matches_open_clip(ours, ref):
    a = ours(CORPUS)
    b = _ref_array(ref, CORPUS)
    assert a.shape == b.shape == (len(CORPUS), 77)
    assert not _show_mismatches(ours, ref, CORPUS)
    np.testing.assert_array_equal(a, b)


def test_encode_matches_open_clip_without_special_tokens(ours, ref):
    for text in CORPUS:
        assert ours.encode(text) == ref.encode(text), repr(text)


def test_long_sentences_are_truncated_like_open_clip(ours, ref):
    a = ours(LONG_SENTENCES)
    np.testing.assert_array_equal(a, _ref_array(ref, LONG_SENTENCES))
    assert len(ours.encode(LONG_SENTENCES[0])) > 77
    row = a[0]
    assert row[0] == ours.sot_token_id and row[-1] == ours.eot_token_id and (row != 0).all()
    # boundary: 75 body tokens fit untouched, 76 lose their last token to eot
    fits, over = ours(["a " * 75, "a " * 76])
    assert fits[-1] == ours.eot_token_id and fits[-2] == ours.encode("a")[0]
    assert over[-1] == ours.eot_token_id and (over[1:-1] == ours.encode("a")[0]).all()


@pytest.mark.parametrize("context_length", [1, 2, 5, 16, 77, 100])
def test_other_context_lengths_match_open_clip(ours, ref, context_length):
    texts = COOKING_PROMPTS[:8] + LONG_SENTENCES[:3] + ["", "hello"]
    a = ours(texts, context_length=context_length)
    assert a.shape == (len(texts), context_length)
    np.testing.assert_array_equal(a, _ref_array(ref, texts, context_length))


def test_single_string_and_empty_inputs(ours, ref):
    a = ours("Melted liquid butter")
    assert a.shape == (1, 77)
    np.testing.assert_array_equal(a, _ref_array(ref, "Melted liquid butter"))
    empty = ours("")
    assert empty[0, 0] == ours.sot_token_id and empty[0, 1] == ours.eot_token_id and not empty[0, 2:].any()
    np.testing.assert_array_equal(ours(["", " ", "\n\t "]), _ref_array(ref, ["", " ", "\n\t "]))
    assert ours([]).shape == (0, 77)
    np.testing.assert_array_equal(ours(("a", "b")), ours(["a", "b"]))  # any sequence of str


def test_special_attributes_match_open_clip(ours, ref):
    assert ours.sot_token_id == ref.sot_token_id == 49406
    assert ours.eot_token_id == ref.eot_token_id == 49407
    assert ours.vocab_size == ref.vocab_size == 49408
    assert ours.context_length == ref.context_length == 77
    assert ClipTokenizer(context_length=32).context_length == 32
    assert ClipTokenizer(context_length=32)("hi").shape == (1, 32)


def test_random_unicode_matches_open_clip_except_mojibake_repair(ours, ref):
    """Fuzz over all of Unicode: every difference must come from ftfy's fix_encoding step
    (the one documented as not reproduced), and the rest of the cleaning must be exact."""
    import ftfy  # comes with open_clip
    from open_clip.tokenizer import whitespace_clean

    rng = random.Random(7)
    tricky = list("<>'sStTrRvVeEmMlLdDſ&#;_\n\r\t \x85\xa0\u3000\u2028\u0345\u200b\ufeff\x1b[01m") + [
        "<start_of_text>",
        "<end_of_text>",
        "'s",
        "'ll",
        "&amp;",
        "&lt;",
        "&#39;",
        "&#x27;",
        "&EACUTE;",
        "&ldquo;",
        "&#8220;",
        "\x1b[31m",
        "\ud83d\ude00",
        "\ud800",
        "e\u0301",
        "ﬁ",
        "Ａ",
        "ｶﾞ",
        "\x93",
        "\x81",
        "İ",
        "ẞ",
        "ῼ",
        "ᾳ",
        "α\u0345",
    ]

    def char():
        r = rng.random()
        if r < 0.3:
            return rng.choice(tricky)
        if r < 0.5:
            return chr(rng.randrange(0x20, 0x250))
        if r < 0.7:
            return chr(rng.randrange(0, 0x3000))
        return chr(rng.randrange(0, 0x110000))

    mojibake_only = 0
    for _ in range(1500):
        text = "".join(char() for _ in range(rng.randrange(0, 20)))
        without_encoding_fix = ftfy.fix_text(text, fix_encoding=False)
        expected_clean = whitespace_clean(html.unescape(html.unescape(without_encoding_fix)).strip()).lower()
        assert clean_text(text) == expected_clean, ascii(text)
        if ours.encode(text) != ref.encode(text):
            assert ftfy.fix_text(text) != without_encoding_fix, ascii(text)
            mojibake_only += 1
    assert mojibake_only < 50  # only the rare strings where ftfy's badness heuristic fires


def test_pretokenizer_matches_regex_pattern_on_every_code_point(ref):
    """Each code point c is probed as 'a' + c + '!' + ' ', whose split under open_clip's
    pattern tells letter / number / other / dropped apart."""
    import regex  # comes with open_clip

    chars = [chr(cp) for cp in range(0x110000) if not 0xD800 <= cp <= 0xDFFF]
    probe = "".join("a" + c + "! " for c in chars)
    assert tk._pretokenize(probe) == regex.findall(ref.pat, probe)
    # and the pattern's alternatives in context, lower- and upper-case
    samples = [
        "it's",
        "IT'S",
        "'sand",
        "''s",
        "x.'s",
        "a'ſ",
        "<start_of_text>x",
        "<START_OF_TEXT>",
        "<<start_of_text>",
        "<ſtart_of_text>",
        "a\u0345b",
        "!\u0345!",
        "12ab",
        "ab12",
        "Ⅻ一二",
        "a\x1cb",
        "a\u200bb",
        "_'_",
        "'ll'LL'Ll",
        "we'd've",
    ]
    for s in samples:
        assert tk._pretokenize(s) == regex.findall(ref.pat, s), s


# --------------------------------------------------------------------------------------
# Documented limitation: no mojibake repair
# --------------------------------------------------------------------------------------


def test_mojibake_is_not_repaired_and_that_is_documented(ours, ref):
    doc = tk.__doc__
    assert "fix_encoding" in doc and "NOT reproduced" in doc and "CafÃ©" in doc
    # open_clip (through ftfy) repairs the mojibake and sees "café" ...
    assert ref.encode("CafÃ©") == ref.encode("Café")
    # ... this tokenizer keeps the characters as written
    assert clean_text("CafÃ©") == "cafã©"
    assert ours.encode("CafÃ©") != ref.encode("CafÃ©")
    assert ours.encode("CafÃ©") == ours.encode("cafã©")
    assert ours.encode("Café") == ref.encode("Café")
    # the rare legitimate pairs the docstring names are the same story
    # entities are decoded before ftfy's repair, so ASCII can turn into mojibake too
    assert "Caf&Atilde;&copy;" in doc
    assert ref.encode("Caf&Atilde;&copy;") == ref.encode("Café")
    assert ours.encode("Caf&Atilde;&copy;") == ours.encode("CafÃ©")
    for pair in ["×²", "É°"]:
        assert pair in doc
        assert ours.encode("3" + pair) != ref.encode("3" + pair)


# --------------------------------------------------------------------------------------
# Vocabulary file and licence
# --------------------------------------------------------------------------------------


def test_shipped_vocab_is_clips(open_clip):
    shipped = tk.default_vocab_path()
    assert shipped.is_file()
    assert vocab_sha256() == CLIP_VOCAB_SHA256
    assert vocab_sha256(shipped) == hashlib.sha256(shipped.read_bytes()).hexdigest()
    original = Path(open_clip.__file__).parent / "bpe_simple_vocab_16e6.txt.gz"
    assert vocab_sha256(original) == vocab_sha256()


def test_licence_notice_ships_beside_the_vocab():
    notice = tk.default_vocab_path().parent / "LICENSE-clip-vocab.txt"
    text = notice.read_text(encoding="utf-8")
    assert "MIT License" in text
    assert "Copyright (c) 2021 OpenAI" in text
    assert "Permission is hereby granted, free of charge" in text
    assert "bpe_simple_vocab_16e6.txt.gz" in text


def test_explicit_vocab_path(ours):
    other = ClipTokenizer(vocab_path=str(tk.default_vocab_path()), context_length=77)
    np.testing.assert_array_equal(other(COOKING_PROMPTS), ours(COOKING_PROMPTS))


def test_bad_vocab_file_is_rejected(tmp_path):
    import gzip

    bad = tmp_path / "vocab.txt.gz"
    with gzip.open(bad, "wt", encoding="utf-8") as fh:
        fh.write("#version: 0.2\ni n\n")
    with pytest.raises(ValueError, match="merges"):
        ClipTokenizer(vocab_path=bad)


# --------------------------------------------------------------------------------------
# Input checking
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [None, 5, 3.5, b"bytes", bytearray(b"x"), object()])
def test_non_string_input_raises_type_error(ours, bad):
    with pytest.raises(TypeError):
        ours(bad)
    with pytest.raises(TypeError, match="str"):
        ours.encode(bad)


def test_non_string_item_raises_type_error(ours):
    with pytest.raises(TypeError, match=r"texts\[1\]"):
        ours(["fine", 3])
    with pytest.raises(TypeError):
        ours([b"bytes"])


@pytest.mark.parametrize("bad", [0, -1])
def test_bad_context_length_raises_value_error(ours, bad):
    with pytest.raises(ValueError, match="context_length"):
        ours("hi", context_length=bad)
    with pytest.raises(ValueError, match="context_length"):
        ClipTokenizer(context_length=bad)


@pytest.mark.parametrize("bad", [7.0, "77", True])
def test_non_integer_context_length_raises_type_error(ours, bad):
    with pytest.raises(TypeError, match="context_length"):
        ours("hi", context_length=bad)


# --------------------------------------------------------------------------------------
# Runtime constraints: stdlib + numpy only; speed
# --------------------------------------------------------------------------------------


def test_module_imports_only_stdlib_and_numpy():
    tree = ast.parse(Path(tk.__file__).read_text(encoding="utf-8"))
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            roots.add(node.module.split(".")[0])
    assert roots <= set(sys.stdlib_module_names) | {"numpy", "__future__"}, roots


def test_importing_tokenizer_pulls_in_no_torch_regex_or_ftfy():
    code = (
        "import sys, cookstate.runtime.tokenizer as t; t.ClipTokenizer()('Boiling water'); "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'regex', 'ftfy', 'open_clip'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_one_prompt_takes_well_under_a_millisecond(ours):
    prompts = COOKING_PROMPTS
    ours(prompts)  # warm the cache
    start = time.perf_counter()
    rounds = 20
    for _ in range(rounds):
        for prompt in prompts:
            ours(prompt)
    per_prompt = (time.perf_counter() - start) / (rounds * len(prompts))
    assert per_prompt < 1e-3, f"{per_prompt * 1e6:.0f} us per prompt"


def test_cleaning_examples():
    assert clean_text("  “Boiling”\u00a0&amp;\tﬁzzing  ") == '"boiling" & fizzing'
    assert clean_text("ＢＯＩＬＩＮＧ　ＷＡＴＥＲ") == "boiling water"
    assert clean_text("cafe\u0301") == unicodedata.normalize("NFC", "café")
    assert clean_text("esc\x1b[31mred\x1b[0m") == "escred"
    assert clean_text("&ldquo;x&rdquo;") == '"x"'
    assert clean_text("<b>&ldquo;x&rdquo;</b>") == "<b>\u201cx\u201d</b>"  # ftfy leaves HTML alone
