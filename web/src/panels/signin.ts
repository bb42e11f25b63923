// Sign-in: the token the page calls with (from `#token=...` or typed here, kept for the browser
// session), shown by its last four characters, with *sign out*.
import { getToken, setToken } from '../api';
import { byId, fill, h } from '../dom';

export class SignInPanel {
  private readonly el = byId('signin');

  /** `onChange`: the token changed (signed in or out). */
  constructor(private readonly onChange: () => void) {
    this.render();
  }

  private render(): void {
    const t = getToken();
    if (t) {
      fill(
        this.el,
        h('span', { class: 'muted' }, `signed in with token …${t.slice(-4)}`),
        ' ',
        h('button', { id: 'signout', class: 'small', onclick: () => this.use(null) }, 'sign out'),
      );
      return;
    }
    const input = h('input', { type: 'password', id: 'token-input', placeholder: 'API token', autocomplete: 'off' });
    const form = h('form', { id: 'signin-form', class: 'row' }, input, ' ', h('button', { class: 'small' }, 'sign in'));
    form.addEventListener('submit', (ev) => {
      ev.preventDefault();
      this.use(input.value);
    });
    fill(this.el, form);
  }

  private use(token: string | null): void {
    setToken(token);
    this.render();
    this.onChange();
  }
}
