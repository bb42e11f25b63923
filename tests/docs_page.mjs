// Runs the API docs page's renderer (server/api/docs.html) on the server's real OpenAPI
// document, with a stand-in DOM: every operation and every schema must come out. Called by
// tests/fuzz_api.sh as `node tests/docs_page.mjs server/api/docs.html URL_OF_OPENAPI_JSON`.
import fs from 'node:fs';

const [htmlPath, docUrl] = process.argv.slice(2);
const html = fs.readFileSync(htmlPath, 'utf8');
const script = html.slice(html.indexOf('<script>') + '<script>'.length, html.indexOf('</script>'));
const doc = await (await fetch(docUrl)).json();
const els = {};
globalThis.document = {
  title: '',
  getElementById: (id) => (els[id] ??= { innerHTML: '', textContent: '', scrollIntoView() {} }),
};
globalThis.location = { hash: '' };
globalThis.fetch = async () => ({ ok: true, json: async () => doc });
// The page's own script, unchanged (it only touches the stand-ins above).
new Function(script)();
await new Promise((r) => setTimeout(r, 50));

const operations = Object.values(doc.paths).flatMap((item) => Object.keys(item)).length;
const schemas = Object.keys(doc.components.schemas).length;
const shownOps = (els.ops?.innerHTML.match(/<details class="op"/g) || []).length;
const shownSchemas = (els.schemas?.innerHTML.match(/<h3 id="schema-/g) || []).length;
console.log(`docs page: ${shownOps}/${operations} operations, ${shownSchemas}/${schemas} schemas rendered`);
if (shownOps !== operations || shownSchemas !== schemas || /undefined/.test(els.ops.innerHTML)) {
  console.error('the docs page does not render the whole document');
  process.exit(1);
}
