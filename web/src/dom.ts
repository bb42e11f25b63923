// Building DOM without markup strings: every value reaches the page as text (`textContent`) or
// as an attribute set one by one, never parsed as HTML, so nothing needs escaping.

/** A child of `h`: a node, text (numbers shown as they print), or nothing (skipped). */
export type Child = Node | string | number | null | undefined | false;

/** Attributes of `h`: `class`, `id`, `title`, `data-*`, ... set as given (`false`/`null`/
 * `undefined` leave one out, `true` sets it empty, e.g. `disabled`); `on<event>` a listener;
 * `style` an object of CSS properties. */
export type Attrs = Record<string, string | number | boolean | null | undefined | EventListener | Partial<CSSStyleDeclaration>>;

/** `document.createElement(tag)` with attributes and children. */
export function h<K extends keyof HTMLElementTagNameMap>(tag: K, attrs?: Attrs | null, ...children: (Child | Child[])[]): HTMLElementTagNameMap[K] {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs ?? {})) {
    if (v === null || v === undefined || v === false) continue;
    if (typeof v === 'function') el.addEventListener(k.replace(/^on/, ''), v);
    else if (k === 'style' && typeof v === 'object') Object.assign(el.style, v);
    else el.setAttribute(k, v === true ? '' : String(v));
  }
  el.append(...nodes(children));
  return el;
}

function nodes(children: (Child | Child[])[]): (Node | string)[] {
  const out: (Node | string)[] = [];
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    out.push(typeof c === 'number' ? String(c) : c);
  }
  return out;
}

/** Replaces the children of `el`. */
export function fill(el: Element, ...children: (Child | Child[])[]): void {
  el.replaceChildren(...nodes(children));
}

/** The element with `id`; a page without it is a build error, so this throws. */
export function byId<T extends HTMLElement = HTMLElement>(id: string): T {
  const el = document.getElementById(id);
  if (!el) throw new Error(`the page has no #${id}`);
  return el as T;
}

/** A `<dl class="kv">` of label/value pairs (a `null` value leaves its pair out). */
export function kv(pairs: [string, Child | Child[], Attrs?][]): HTMLDListElement {
  return h(
    'dl',
    { class: 'kv' },
    pairs.filter(([, v]) => v !== null).flatMap(([k, v, attrs]) => [h('dt', null, k), h('dd', attrs ?? null, v)]),
  );
}
